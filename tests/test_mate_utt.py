"""MATE and UTT: shapes, masking, causality, KV-cached sampling, overfitting."""

import pytest
import torch
import torch.nn.functional as F

from ude_core.models.config import MATEConfig, UTTConfig, default_config, paper_config
from ude_core.models.discriminator import Discriminator, discriminator_loss, generator_loss
from ude_core.models.mate import MATE
from ude_core.models import utt as utt_module
from ude_core.models.utt import UTT, filter_logits, sample_logits

K, W = 32, 32


def tiny_mate():
    return MATE(MATEConfig(width=W, heads=4, ff=64, layers=2, max_len=64, dropout=0.0), text_dim=10, audio_dim=438)


def tiny_utt(**kw):
    cfg = UTTConfig(width=W, heads=4, layers=2, block_size=24, max_cond_len=64, noise_dim=8, dropout=0.0, **kw)
    return UTT(cfg, codebook_size=K, cond_dim=W)


def drawn_logits(monkeypatch, run):
    """(what `run()` returns, the logits (B, steps, K) each sampling step drew from)."""
    seen, real = [], utt_module.sample_logits

    def spy(logits, *args, **kw):
        seen.append(logits.clone())
        return real(logits, *args, **kw)

    with monkeypatch.context() as m:
        m.setattr(utt_module, "sample_logits", spy)
        out = run()
    return out, torch.stack(seen, dim=1)


def condition(b=2, length=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    glob = torch.randn(b, W, generator=g)
    seq = torch.randn(b, length, W, generator=g)
    mask = torch.ones(b, length, dtype=torch.bool)
    mask[1, length - 2:] = False  # second item has two padded positions
    return glob, seq, mask


# --- MATE -----------------------------------------------------------------------------
def test_mate_shapes_and_padding():
    torch.manual_seed(0)
    mate = tiny_mate().eval()
    x = torch.randn(2, 7, 10)
    mask = torch.tensor([[True] * 7, [True] * 4 + [False] * 3])
    glob, seq, m = mate(x, mask, "text")
    assert glob.shape == (2, W) and seq.shape == (2, 7, W) and torch.equal(m, mask)
    x2 = x.clone()
    x2[1, 4:] = 100.0  # padded positions must not matter
    glob2, seq2, _ = mate(x2, mask, "text")
    assert torch.allclose(glob, glob2, atol=1e-5) and torch.allclose(seq[1, :4], seq2[1, :4], atol=1e-5)
    a_glob, a_seq, a_mask = mate(torch.randn(1, 20, 438), None, "audio")
    assert a_glob.shape == (1, W) and a_seq.shape == (1, 20, W) and a_mask.all()


def test_mate_rejects_bad_input():
    mate = tiny_mate()
    with pytest.raises(ValueError, match="modality"):
        mate(torch.randn(1, 3, 10), None, "video")
    with pytest.raises(ValueError, match="exceeds"):
        mate(torch.randn(1, 64, 438), None, "audio")
    with pytest.raises(ValueError, match="438"):
        mate(torch.randn(1, 3, 10), None, "audio")


@pytest.mark.parametrize("make", [paper_config, default_config])
def test_shapes_of_both_presets(make):
    torch.manual_seed(0)
    cfg = make()
    mate = MATE(cfg.mate, cfg.text_dim, cfg.audio_dim).eval()
    utt = UTT(cfg.utt, cfg.codebook_size, cfg.mate.width).eval()
    disc = Discriminator(cfg.utt, cfg.frame_dim, cfg.mate.width, cfg.downsample)
    with torch.no_grad():
        glob, seq, mask = mate(torch.randn(1, 9, cfg.text_dim), None, "text")
        tokens = torch.randint(0, cfg.codebook_size, (1, 5))
        assert utt(glob, seq, mask, tokens).shape == (1, 5, cfg.codebook_size)
        out = utt.sample(glob, seq, mask, 3, prefix=tokens[:, :2], generator=torch.Generator().manual_seed(0))
        assert out.shape == (1, 5)
        caches, cond_mask = utt.condition_cache(glob, seq, mask, torch.zeros(1, cfg.utt.noise_dim))
        assert utt.sample_after(caches, cond_mask, 3, prefix=tokens[:, :2]).shape == (1, 5)
        assert disc(torch.randn(1, 20, cfg.frame_dim), glob).shape == (1, 5)


# --- UTT masking ------------------------------------------------------------------------
def test_changing_a_later_token_never_changes_an_earlier_logit():
    torch.manual_seed(0)
    utt = tiny_utt().eval()
    glob, seq, mask = condition()
    tokens = torch.randint(0, K, (2, 10))
    base = utt(glob, seq, mask, tokens)
    for j in range(10):
        t2 = tokens.clone()
        t2[:, j] = (t2[:, j] + 1) % K
        out = utt(glob, seq, mask, t2)
        # logit i sees tokens < i: logits 0..j are untouched, logit j+1 must react
        assert torch.allclose(out[:, : j + 1], base[:, : j + 1], atol=1e-6)
        if j + 1 < 10:
            assert not torch.allclose(out[:, j + 1], base[:, j + 1], atol=1e-4)


def test_history_is_what_the_logits_see_and_defaults_to_the_targets():
    torch.manual_seed(0)
    utt = tiny_utt().eval()
    glob, seq, mask = condition()
    tokens = torch.randint(0, K, (2, 10))
    other = (tokens + 1) % K
    assert torch.equal(utt(glob, seq, mask, tokens, history=tokens), utt(glob, seq, mask, tokens))
    assert torch.allclose(utt(glob, seq, mask, tokens, history=other), utt(glob, seq, mask, other), atol=1e-6)
    with pytest.raises(ValueError, match="history"):
        utt(glob, seq, mask, tokens, history=other + K)


def test_every_condition_position_is_visible_to_the_first_logit():
    torch.manual_seed(0)
    utt = tiny_utt().eval()
    glob, seq, mask = condition()
    tokens = torch.randint(0, K, (2, 4))
    base = utt(glob, seq, mask, tokens)[:, 0]
    bump = torch.randn(W, generator=torch.Generator().manual_seed(9))  # not constant: LayerNorm removes that
    g2 = glob + bump
    assert not torch.allclose(utt(g2, seq, mask, tokens)[:, 0], base, atol=1e-4)
    for pos in range(seq.shape[1]):
        s2 = seq.clone()
        s2[:, pos] += bump
        out = utt(glob, s2, mask, tokens)
        for b in range(2):
            if mask[b, pos]:
                assert not torch.allclose(out[b, 0], base[b], atol=1e-4), (b, pos)
            else:  # padding is invisible to every position
                assert torch.allclose(out[b], utt(glob, seq, mask, tokens)[b], atol=1e-6)


def test_padding_positions_do_not_matter():
    torch.manual_seed(0)
    utt = tiny_utt().eval()
    glob, seq, mask = condition()
    tokens = torch.randint(0, K, (2, 6))
    s2 = seq.clone()
    s2[~mask] = 1e3
    assert torch.allclose(utt(glob, seq, mask, tokens), utt(glob, s2, mask, tokens), atol=1e-5)
    # shorter condition with the padding cut off gives the same answer
    short = utt(glob[1:], seq[1:, :4], mask[1:, :4], tokens[1:])
    assert torch.allclose(short, utt(glob, seq, mask, tokens)[1:], atol=1e-5)


@pytest.mark.parametrize("path", ["cache", "recompute", "condition_cache"])
def test_sampling_draws_from_the_teacher_forced_logits(monkeypatch, path):
    """Each token generation draws (KV-cached, recomputed, or after a condition cache as
    the music window runs) comes from the logits that teacher forcing gives the tokens
    drawn before it: training and generation see the same model."""
    torch.manual_seed(0)
    utt = tiny_utt().eval()
    glob, seq, mask = condition()
    prefix, z = torch.randint(0, K, (2, 3)), torch.zeros(2, 8)

    def run():
        gen = torch.Generator().manual_seed(7)
        if path == "condition_cache":
            caches, cond_mask = utt.condition_cache(glob, seq, mask, z)
            return utt.sample_after(caches, cond_mask, 7, prefix=prefix, generator=gen)
        return utt.sample(glob, seq, mask, 7, prefix=prefix, z=z, generator=gen, use_cache=path == "cache")

    out, drawn = drawn_logits(monkeypatch, run)
    assert out.shape == (2, 10) and torch.equal(out[:, :3], prefix) and drawn.shape == (2, 7, K)
    forced = utt(glob, seq, mask, out, z=z)
    assert torch.allclose(drawn, forced[:, 3:], atol=1e-5)
    # greedy: each new token is the argmax of its teacher-forced logit
    greedy = utt.sample(glob, seq, mask, 7, prefix=prefix, z=z, temperature=0.0)
    assert torch.equal(greedy[:, 3:], utt(glob, seq, mask, greedy, z=z)[:, 3:].argmax(-1))


def test_noise_branch_moves_the_condition():
    torch.manual_seed(0)
    utt = tiny_utt().eval()
    glob, seq, mask = condition()
    tokens = torch.randint(0, K, (2, 3))
    zero = torch.zeros(2, 8)
    assert torch.equal(utt(glob, seq, mask, tokens), utt(glob, seq, mask, tokens, z=zero))  # eval: z=None is 0
    assert not torch.allclose(utt(glob, seq, mask, tokens, z=zero + 0.1), utt(glob, seq, mask, tokens), atol=1e-5)
    z = utt.draw_noise(1000, torch.Generator().manual_seed(0))
    assert z.abs().max() <= 0.1 and z.abs().max() > 0.09


# --- sampling ------------------------------------------------------------------------------
@pytest.mark.parametrize("opts", [
    dict(),
    dict(prefix=True),
    dict(top_k=5),
    dict(top_p=0.8, temperature=0.7),
    dict(prefix=True, top_k=8, top_p=0.9),
    dict(temperature=0.0),
])
def test_kv_cache_equals_uncached_sampling(opts):
    torch.manual_seed(0)
    utt = tiny_utt(noise_scale=0.5)
    glob, seq, mask = condition(b=3, seed=1)
    mask[2, 1] = False
    opts = dict(opts)
    prefix = torch.randint(0, K, (3, 5)) if opts.pop("prefix", False) else None
    outs = []
    for cache in (True, False):
        gen = torch.Generator().manual_seed(123)
        outs.append(utt.sample(glob, seq, mask, 12, prefix=prefix, generator=gen, use_cache=cache, **opts))
    assert torch.equal(outs[0], outs[1])
    assert outs[0].shape == (3, 12 + (0 if prefix is None else 5))
    assert int(outs[0].min()) >= 0 and int(outs[0].max()) < K  # never the start token
    if prefix is not None:
        assert torch.equal(outs[0][:, :5], prefix)
    assert utt.training  # sample() restores the mode it found


def test_sampling_is_seeded_and_varies_with_the_seed():
    torch.manual_seed(0)
    utt = tiny_utt().eval()
    glob, seq, mask = condition()
    run = lambda s: utt.sample(glob, seq, mask, 16, generator=torch.Generator().manual_seed(s))  # noqa: E731
    assert torch.equal(run(1), run(1))
    assert not torch.equal(run(1), run(2))


def test_sample_limits():
    utt = tiny_utt()
    glob, seq, mask = condition()
    with pytest.raises(ValueError, match="block size|at most"):
        utt.sample(glob, seq, mask, 20, prefix=torch.zeros(2, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="out of range"):
        utt.sample(glob, seq, mask, 2, prefix=torch.full((2, 1), K))
    out = utt.sample(glob, seq, mask, 0, prefix=torch.ones(2, 3, dtype=torch.long))
    assert torch.equal(out, torch.ones(2, 3, dtype=torch.long))


def test_filter_logits_top_k_and_top_p():
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.15, 0.05]]))
    assert torch.isfinite(filter_logits(logits, top_k=2)).tolist() == [[True, True, False, False]]
    assert torch.isfinite(filter_logits(logits, top_p=0.7)).tolist() == [[True, True, False, False]]
    assert torch.isfinite(filter_logits(logits, top_p=0.85)).tolist() == [[True, True, True, False]]
    assert torch.isfinite(filter_logits(logits, top_p=0.1)).tolist() == [[True, False, False, False]]
    g = torch.Generator().manual_seed(0)
    draws = torch.stack([sample_logits(logits, top_k=2, generator=g) for _ in range(400)])
    assert set(draws.flatten().tolist()) == {0, 1}
    frac0 = (draws == 0).float().mean().item()
    assert abs(frac0 - 0.5 / 0.8) < 0.08  # renormalised over the two survivors


def test_tiny_utt_overfits_token_sequences():
    """Cross-entropy falls at least 20x in 150 steps (from ln 32 ~ 3.5); greedy decoding then
    reproduces every training sequence from its condition."""
    torch.manual_seed(0)
    utt = tiny_utt()
    glob, seq, _ = condition(b=4, seed=3)
    mask = torch.ones(4, seq.shape[1], dtype=torch.bool)
    tokens = torch.randint(0, K, (4, 12), generator=torch.Generator().manual_seed(4))
    opt = torch.optim.AdamW(utt.parameters(), 3e-3)
    first = None
    for _ in range(150):
        loss = F.cross_entropy(utt(glob, seq, mask, tokens).reshape(-1, K), tokens.reshape(-1))
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first / 20, (first, loss.item())
    out = utt.sample(glob, seq, mask, 12, temperature=0.0, z=torch.zeros(4, 8))
    assert torch.equal(out, tokens)


def test_discriminator_scores_patches_and_losses():
    torch.manual_seed(0)
    cfg = UTTConfig(width=W, heads=4, disc_width=W, disc_heads=4, disc_layers=2)
    disc = Discriminator(cfg, frame_dim=12, cond_dim=W)
    x = torch.randn(3, 16, 12)
    glob = torch.randn(3, W)
    scores = disc(x, glob)
    assert scores.shape == (3, 4)
    assert not torch.allclose(disc(x, glob + 1), scores)  # conditional on the global embedding
    assert discriminator_loss(scores, scores).item() > 0 and generator_loss(scores).item() > 0
    with pytest.raises(ValueError, match="discriminator expects"):
        disc(torch.randn(1, 15, 12), glob[:1])


# --- aligned audio (our addition) -------------------------------------------------------
def test_audio_slots_average_each_tokens_frames():
    from ude_core.models.utt import audio_slots

    seq = torch.arange(2 * 25 * 3, dtype=torch.float32).view(2, 25, 3)
    slots = audio_slots(seq, 12)
    assert slots.shape == (2, 2, 3)
    assert torch.allclose(slots[1, 1], seq[1, 12:24].mean(0))


def aligned_utt():
    torch.manual_seed(3)
    utt = tiny_utt(aligned_audio=True).eval()
    torch.nn.init.normal_(utt.slot_proj.weight, 0.0, 0.5)  # as after training: not zero
    return utt


def test_aligned_audio_starts_as_if_absent_and_then_reaches_its_own_position():
    glob, seq, mask = condition(length=12)
    tokens = torch.randint(0, K, (2, 10), generator=torch.Generator().manual_seed(1))
    slots = torch.randn(2, 10, W, generator=torch.Generator().manual_seed(2))
    torch.manual_seed(3)
    fresh = tiny_utt(aligned_audio=True).eval()
    assert torch.equal(fresh(glob, seq, mask, tokens, slots=slots), fresh(glob, seq, mask, tokens))
    utt = aligned_utt()
    base = utt(glob, seq, mask, tokens, slots=slots)
    moved = slots.clone()
    moved[:, 6] += 1.0  # the music of slot 6 changes the logits of slot 6 on, never earlier ones
    out = utt(glob, seq, mask, tokens, slots=moved)
    assert torch.allclose(out[:, :6], base[:, :6], atol=1e-6)
    assert not torch.allclose(out[:, 6], base[:, 6], atol=1e-4)


def test_aligned_audio_kv_cache_and_sliding_step_agree_with_recomputation(monkeypatch):
    glob, seq, mask = condition(length=12)
    slots = torch.randn(2, 20, W, generator=torch.Generator().manual_seed(2))
    prefix = torch.randint(0, K, (2, 3), generator=torch.Generator().manual_seed(4))
    utt, z = aligned_utt(), torch.zeros(2, 8)
    outs = [utt.sample(glob, seq, mask, 12, prefix=prefix, z=z, generator=torch.Generator().manual_seed(5),
                       use_cache=cache, slots=slots) for cache in (True, False)]
    assert torch.equal(outs[0], outs[1])
    tokens = outs[0]
    forced = utt(glob, seq, mask, tokens, z=z, slots=slots)
    # one step of the music window as generation runs it: a condition cache, then one token
    caches, cond_mask = utt.condition_cache(glob, seq, mask, z)
    _, drawn = drawn_logits(monkeypatch, lambda: utt.sample_after(caches, cond_mask, 1, prefix=tokens[:, :9],
                                                                  slots=slots))
    assert torch.allclose(drawn[:, 0], forced[:, 9], atol=1e-5)
