"""Gaussian diffusion (schedule, closed form, samplers) and the Diffusion Motion Decoder."""

import math

import pytest
import torch

from ude_core.models.config import DMDConfig, default_config, paper_config
from ude_core.models.diffusion import GaussianDiffusion
from ude_core.models.dmd import DMD
from ude_core.errors import Cancelled, UDEError

D, K = 12, 32


def gaussian_eps(mu: float, s: float, diff: GaussianDiffusion):
    """The exact epsilon predictor for data x0 ~ N(mu, s^2): E[eps | x_t]."""
    def eps_fn(x, t):
        ab = diff.alpha_bar[t].to(x.dtype).view(-1, *([1] * (x.dim() - 1)))
        return (1 - ab).sqrt() * (x - ab.sqrt() * mu) / (ab * s * s + 1 - ab)
    return eps_fn


def test_linear_schedule_and_alpha_bar():
    diff = GaussianDiffusion(1000, "linear", 1e-4, 0.02)
    assert diff.betas[0].item() == pytest.approx(1e-4) and diff.betas[-1].item() == pytest.approx(0.02)
    assert torch.allclose(diff.alpha_bar, torch.cumprod(1 - diff.betas, 0))
    assert diff.alpha_bar[-1].item() < 1e-4  # x_T is essentially pure noise
    cos = GaussianDiffusion(100, "cosine")
    assert (cos.betas > 0).all() and (cos.betas <= 0.999).all()
    with pytest.raises(ValueError, match="schedule"):
        GaussianDiffusion(10, "quadratic")


def test_q_sample_matches_the_markov_chain():
    """Closed form q(x_t|x_0) against iterating q(x_t|x_{t-1}) step by step: analytically
    (mean factor and variance recursions) and statistically (20k chains)."""
    diff = GaussianDiffusion(1000)
    mean_factor, var = 1.0, 0.0
    for t in range(1000):
        mean_factor *= math.sqrt(1 - diff.betas[t].item())
        var = (1 - diff.betas[t].item()) * var + diff.betas[t].item()
        if t in (0, 9, 99, 499, 999):
            assert mean_factor == pytest.approx(diff.alpha_bar[t].sqrt().item(), rel=1e-9)
            assert var == pytest.approx(1 - diff.alpha_bar[t].item(), rel=1e-9)

    g = torch.Generator().manual_seed(0)
    n, x0 = 20000, 1.5
    x = torch.full((n,), x0, dtype=torch.float64)
    checks = {}
    for t in range(300):
        b = diff.betas[t].item()
        x = math.sqrt(1 - b) * x + math.sqrt(b) * torch.randn(n, generator=g, dtype=torch.float64)
        if t in (9, 99, 299):
            checks[t] = x.clone()
    for t, chain in checks.items():
        closed = diff.q_sample(torch.full((n,), x0, dtype=torch.float64), torch.full((n,), t),
                               torch.randn(n, generator=g, dtype=torch.float64))
        sd = math.sqrt(1 - diff.alpha_bar[t].item())
        for sample in (chain, closed):
            assert abs(sample.mean().item() - math.sqrt(diff.alpha_bar[t].item()) * x0) < 4 * sd / math.sqrt(n)
            assert sample.std().item() == pytest.approx(sd, rel=0.03)


def test_q_sample_uses_each_items_own_step():
    diff = GaussianDiffusion(100)
    x0, noise = torch.ones(3, 4, 2), torch.full((3, 4, 2), 2.0)
    t = torch.tensor([0, 50, 99])
    out = diff.q_sample(x0, t, noise)
    for i in range(3):
        ab = diff.alpha_bar[t[i]].item()
        assert torch.allclose(out[i], torch.full((4, 2), math.sqrt(ab) + 2 * math.sqrt(1 - ab)))


def test_training_loss_mask_ignores_masked_frames():
    diff = GaussianDiffusion(100)
    x0 = torch.randn(2, 8, 3)
    mask = torch.zeros(2, 8, dtype=torch.bool)
    mask[:, :5] = True
    noise = torch.randn(2, 8, 3)
    t = torch.tensor([3, 70])

    def eps_fn(x, tt):  # exact on valid frames, garbage on the rest
        out = noise.clone()
        out[:, 5:] = 1e3
        return out
    assert diff.training_loss(eps_fn, x0, mask=mask, t=t, noise=noise).item() == 0.0
    assert diff.training_loss(eps_fn, x0, t=t, noise=noise).item() > 1.0


def test_ddim_timesteps_are_evenly_spaced():
    diff = GaussianDiffusion(1000)
    assert diff.ddim_timesteps(1000) == list(range(1000))
    for steps in (1, 2, 7, 20, 333):
        ts = diff.ddim_timesteps(steps)
        assert len(ts) == steps and ts[-1] == 999 and len(set(ts)) == steps
        if steps > 1:
            assert ts[0] == 0 and max(b - a for a, b in zip(ts, ts[1:])) - min(b - a for a, b in zip(ts, ts[1:])) <= 1
    with pytest.raises(ValueError, match="DDIM steps"):
        diff.ddim_timesteps(1001)


def test_ddim_with_all_steps_and_eta_one_is_ddpm():
    diff = GaussianDiffusion(50, beta_end=0.2)
    eps = gaussian_eps(0.7, 0.3, diff)
    a = diff.ddpm_sample(eps, (64, 3), generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    b = diff.ddim_sample(eps, (64, 3), steps=50, eta=1.0, generator=torch.Generator().manual_seed(5),
                         dtype=torch.float64)
    assert torch.allclose(a, b, atol=1e-9)


def test_samplers_are_deterministic_under_a_seed():
    diff = GaussianDiffusion(100)
    eps = gaussian_eps(0.0, 1.0, diff)
    for run in (lambda s: diff.ddpm_sample(eps, (4, 5), generator=torch.Generator().manual_seed(s)),
                lambda s: diff.ddim_sample(eps, (4, 5), steps=10, eta=0.5, generator=torch.Generator().manual_seed(s)),
                lambda s: diff.ddim_sample(eps, (4, 5), steps=10, generator=torch.Generator().manual_seed(s))):
        assert torch.equal(run(1), run(1))
        assert not torch.equal(run(1), run(2))


@pytest.mark.parametrize("sampler,steps,eta,rel", [
    ("ddpm", 1000, None, 0.05),
    ("ddim", 1000, 0.0, 0.05),
    ("ddim", 1000, 1.0, 0.05),
    ("ddim", 50, 0.0, 0.15),  # few DDIM steps shrink the spread a little (discretisation)
])
def test_samplers_recover_gaussian_data_with_the_exact_denoiser(sampler, steps, eta, rel):
    diff = GaussianDiffusion(1000)
    mu, s = 0.8, 0.25
    eps = gaussian_eps(mu, s, diff)
    g = torch.Generator().manual_seed(0)
    if sampler == "ddpm":
        x = diff.ddpm_sample(eps, (4000,), generator=g, dtype=torch.float64)
    else:
        x = diff.ddim_sample(eps, (4000,), steps=steps, eta=eta, generator=g, dtype=torch.float64)
    assert x.mean().item() == pytest.approx(mu, abs=0.02)
    assert x.std().item() == pytest.approx(s, rel=rel)


@pytest.mark.parametrize("sampler,steps,eta", [("ddpm", None, None), ("ddim", 10, 0.0), ("ddim", 10, 1.0)])
def test_known_channels_end_at_their_values_and_leave_the_rest_alone(sampler, steps, eta):
    """The exact denoiser treats channels independently, so imputing some must not move the others."""
    diff = GaussianDiffusion(100)
    eps = gaussian_eps(0.5, 0.3, diff)
    values = torch.randn(3, 6, 4, dtype=torch.float64)
    mask = torch.tensor([True, False, True, False])
    kw = {} if eta is None else {"eta": eta}

    def run(known):
        return diff.sample(eps, (3, 6, 4), sampler, steps, generator=torch.Generator().manual_seed(2),
                           dtype=torch.float64, known=known, **kw)
    free, held = run(None), run((values, mask))
    assert torch.allclose(held[..., mask], values[..., mask], atol=1e-9)
    assert torch.allclose(held[..., ~mask], free[..., ~mask], atol=1e-9)
    assert torch.allclose(run((values, torch.zeros(4, dtype=torch.bool))), free, atol=1e-12)


def test_progress_and_cancel():
    diff = GaussianDiffusion(100)
    eps = gaussian_eps(0.0, 1.0, diff)
    seen = []
    diff.ddim_sample(eps, (2, 3), steps=7, progress=lambda i, n: seen.append((i, n)))
    assert seen == [(i, 7) for i in range(1, 8)]
    calls = []
    with pytest.raises(Cancelled):
        diff.ddpm_sample(eps, (2, 3), cancel=lambda: calls.append(1) or len(calls) > 3)
    assert len(calls) == 4


# --- DMD --------------------------------------------------------------------------------
def tiny_dmd():
    cfg = DMDConfig(width=32, heads=2, ff=64, enc_layers=1, dec_layers=2, dropout=0.0, num_steps=100)
    return DMD(cfg, D, K)


@pytest.mark.parametrize("make", [paper_config, default_config])
def test_dmd_shapes_of_both_presets(make):
    torch.manual_seed(0)
    cfg = make()
    dmd = DMD(cfg.dmd, cfg.frame_dim, cfg.codebook_size).eval()
    tokens = torch.randint(0, cfg.codebook_size, (2, 5))
    with torch.no_grad():
        eps = dmd(torch.randn(2, 20, cfg.frame_dim), torch.tensor([0, 999]), tokens)
    assert eps.shape == (2, 20, cfg.frame_dim)


def test_condition_is_cached_and_broadcasts():
    torch.manual_seed(0)
    dmd = tiny_dmd().eval()
    tokens = torch.randint(0, K, (1, 6))
    x = torch.randn(3, 24, D)
    t = torch.tensor([1, 50, 99])
    with torch.no_grad():
        direct = dmd(x, t, tokens.expand(3, -1))
        fn = dmd.denoiser(tokens)  # one (1, N) condition serves three samples
        assert torch.allclose(fn(x, t), direct, atol=1e-5)
        other = dmd(x, t, (tokens + 1) % K)
    assert not torch.allclose(other, direct, atol=1e-4)  # the tokens condition the output
    with pytest.raises(ValueError, match="out of range"):
        dmd.condition(torch.full((1, 3), K))


def test_dmd_sample_shape_and_seed():
    torch.manual_seed(0)
    dmd = tiny_dmd()
    diff = GaussianDiffusion(100)
    tokens = torch.randint(0, K, (2, 4))
    a = dmd.sample(tokens, diff, num_samples=3, steps=5, generator=torch.Generator().manual_seed(0))
    b = dmd.sample(tokens, diff, num_samples=3, steps=5, generator=torch.Generator().manual_seed(0))
    assert a.shape == (6, 16, D) and torch.equal(a, b) and dmd.training


def test_tiny_dmd_overfits_two_clips():
    """Epsilon loss on a fixed set of (t, noise) falls at least 4x in 300 steps (~3 s)."""
    torch.manual_seed(0)
    dmd = tiny_dmd()
    diff = GaussianDiffusion(100)
    t_ = torch.linspace(0, 1, 32)
    clips = torch.stack([torch.stack([torch.sin(2 * math.pi * (k + 1) * t_ + j) for j in range(D)], -1)
                         for k in range(2)])
    tokens = torch.randint(0, K, (2, 8))
    g = torch.Generator().manual_seed(1)
    t_fix, n_fix = torch.randint(0, 100, (64,), generator=g), torch.randn(64, 32, D, generator=g)

    def held_out():
        with torch.no_grad():
            return diff.training_loss(lambda x, t: dmd(x, t, tokens.repeat(32, 1)), clips.repeat(32, 1, 1),
                                      t=t_fix, noise=n_fix).item()
    first = held_out()
    opt = torch.optim.Adam(dmd.parameters(), 2e-3)
    for _ in range(300):
        loss = diff.training_loss(lambda x, t: dmd(x, t, tokens.repeat(8, 1)), clips.repeat(8, 1, 1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert held_out() < first / 4


# --- x0 and v prediction, the per-frame condition -------------------------------------------
def gaussian_x0(mu: float, s: float, diff: GaussianDiffusion):
    """The exact x0 predictor for data x0 ~ N(mu, s^2): E[x0 | x_t]."""
    def x0_fn(x, t):
        ab = diff.alpha_bar[t].to(x.dtype).view(-1, *([1] * (x.dim() - 1)))
        return mu + ab.sqrt() * s * s * (x - ab.sqrt() * mu) / (ab * s * s + 1 - ab)
    return x0_fn


def gaussian_v(mu: float, s: float, diff: GaussianDiffusion):
    """The exact v predictor, sqrt(abar) eps - sqrt(1 - abar) x0, from the two above."""
    eps, x0 = gaussian_eps(mu, s, diff), gaussian_x0(mu, s, diff)

    def v_fn(x, t):
        ab = diff.alpha_bar[t].to(x.dtype).view(-1, *([1] * (x.dim() - 1)))
        return ab.sqrt() * eps(x, t) - (1 - ab).sqrt() * x0(x, t)
    return v_fn


@pytest.mark.parametrize("prediction,exact", [("sample", gaussian_x0), ("v", gaussian_v)])
@pytest.mark.parametrize("sampler,steps,eta", [("ddpm", None, None), ("ddim", 20, 0.0), ("ddim", 50, 1.0)])
def test_x0_and_v_prediction_sample_as_the_same_denoiser_in_epsilon_form(prediction, exact, sampler, steps, eta):
    """The exact denoiser written as x0 or v gives the samples it gives written as epsilon."""
    mu, s = 0.8, 0.25
    eps_diff, other = GaussianDiffusion(1000), GaussianDiffusion(1000, prediction=prediction)
    kw = {} if eta is None else {"eta": eta}

    def run(diff, fn):
        return diff.sample(fn, (256, 3), sampler, steps, generator=torch.Generator().manual_seed(4),
                           dtype=torch.float64, **kw)
    a, b = run(eps_diff, gaussian_eps(mu, s, eps_diff)), run(other, exact(mu, s, other))
    assert torch.allclose(a, b, atol=1e-6)
    assert b.mean().item() == pytest.approx(mu, abs=0.05)  # spread: test_samplers_recover_gaussian_data...


def test_training_loss_targets_x0_or_v():
    x0, noise, t = torch.randn(2, 8, 3), torch.randn(2, 8, 3), torch.tensor([3, 70])
    diff = GaussianDiffusion(100, prediction="sample")
    assert diff.training_loss(lambda x, tt: x0, x0, t=t, noise=noise).item() == 0.0
    assert diff.training_loss(lambda x, tt: noise, x0, t=t, noise=noise).item() > 0.5
    diff = GaussianDiffusion(100, prediction="v")
    ab = diff.alpha_bar[t].float().view(-1, 1, 1)
    v = ab.sqrt() * noise - (1 - ab).sqrt() * x0
    assert diff.training_loss(lambda x, tt: v, x0, t=t, noise=noise).item() < 1e-12
    eps, back = diff.eps_and_x0(v[1:], diff.q_sample(x0, t, noise)[1:], t[1:])
    assert torch.allclose(back, x0[1:], atol=1e-5) and torch.allclose(eps, noise[1:], atol=1e-5)


def test_velocity_term_penalises_jitter_not_an_offset():
    """Two x0 predictions with the same per-frame error: a constant offset and an offset
    that flips sign every frame. Only the velocity term tells them apart."""
    diff = GaussianDiffusion(100, prediction="sample")
    x0, t = torch.randn(2, 8, 3), torch.tensor([3, 70])
    flip = torch.tensor([1.0, -1.0]).repeat(4).view(1, 8, 1)
    smooth = diff.training_loss(lambda x, tt: x0 + 0.1, x0, t=t)
    jitter = diff.training_loss(lambda x, tt: x0 + 0.1 * flip, x0, t=t)
    assert smooth.item() == pytest.approx(jitter.item())
    smooth = diff.training_loss(lambda x, tt: x0 + 0.1, x0, t=t, vel_weight=1.0)
    jitter = diff.training_loss(lambda x, tt: x0 + 0.1 * flip, x0, t=t, vel_weight=1.0)
    assert smooth.item() == pytest.approx(0.01) and jitter.item() == pytest.approx(0.01 + 0.04)
    with pytest.raises(ValueError, match="prediction"):
        GaussianDiffusion(10, prediction="velocity")
    with pytest.raises(UDEError):
        default_config().__class__.from_dict({**default_config().to_dict(),
                                             "dmd": {**default_config().to_dict()["dmd"], "prediction": "x0"}})


def test_channel_weights_scale_both_terms_per_channel():
    diff = GaussianDiffusion(100, prediction="sample")
    x0, t = torch.randn(2, 8, 5), torch.tensor([3, 70])
    off = torch.zeros(1, 1, 5)
    off[..., 0] = 0.1  # an error on the first (root) channel only
    w = torch.from_numpy(DMD(DMDConfig(width=32, heads=2, ff=64, enc_layers=1, dec_layers=1, root_weight=10.0),
                             5, K).channel_weights.numpy())
    assert w.tolist() == [10.0, 10.0, 10.0, 1.0, 1.0]
    plain = diff.training_loss(lambda x, tt: x0 + off, x0, t=t)
    heavy = diff.training_loss(lambda x, tt: x0 + off, x0, t=t, weights=w)
    assert heavy.item() == pytest.approx(10 * plain.item())
    off[..., 0], off[..., 4] = 0.0, 0.1  # the same error on a body channel is not weighted
    assert diff.training_loss(lambda x, tt: x0 + off, x0, t=t, weights=w).item() == pytest.approx(plain.item())


def frame_dmd(prediction="sample"):
    cfg = DMDConfig(width=32, heads=2, ff=64, enc_layers=1, dec_layers=2, dropout=0.0, num_steps=100,
                    prediction=prediction, frame_condition=True)
    return DMD(cfg, D, K, frames_per_token=4)


def test_frame_condition_puts_each_token_under_its_frames():
    torch.manual_seed(0)
    dmd = frame_dmd().eval()
    tokens = torch.randint(0, K, (1, 6))
    x, t = torch.randn(3, 24, D), torch.tensor([1, 50, 99])
    with torch.no_grad():
        cond = dmd.condition(tokens)
        assert cond.per_frame.shape == (1, 24, 32) and cond.pooled.shape == (1, 32)
        assert torch.allclose(dmd.denoiser(tokens)(x, t), dmd(x, t, tokens.expand(3, -1)), atol=1e-5)
        with pytest.raises(ValueError, match="6 tokens cover 24 frames, not 20"):
            dmd(x[:, :20], t, tokens)
    assert tiny_dmd().condition(tokens).per_frame is None  # the paper's DMD: the pooled vector only


@pytest.mark.parametrize("prediction,vel_weight", [("sample", 0.5), ("v", 0.0)])
def test_tiny_dmd_with_frame_condition_decodes_its_tokens(prediction, vel_weight):
    """Two clips, each its own token sequence: after 300 steps (~3 s) DDIM at 10 steps gives
    back the clip its tokens name, nearer to it than to the other clip."""
    torch.manual_seed(0)
    dmd = frame_dmd(prediction)
    diff = GaussianDiffusion(100, beta_end=0.2, prediction=prediction)  # x_T is pure noise after 100 steps
    t_ = torch.linspace(0, 1, 32)
    clips = torch.stack([torch.stack([torch.sin(2 * math.pi * (k + 1) * t_ + j) for j in range(D)], -1)
                         for k in range(2)])
    tokens = torch.stack([torch.arange(8), torch.arange(8, 16)])
    opt = torch.optim.Adam(dmd.parameters(), 2e-3)
    for _ in range(300):
        loss = diff.training_loss(lambda x, t: dmd(x, t, tokens.repeat(8, 1)), clips.repeat(8, 1, 1),
                                  vel_weight=vel_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = dmd.sample(tokens, diff, steps=10, generator=torch.Generator().manual_seed(0))
    own = ((out - clips) ** 2).mean(dim=(1, 2))
    other = ((out - clips.flip(0)) ** 2).mean(dim=(1, 2))
    assert (own < 0.1).all() and (own < other / 5).all()
