"""Motion Quantization (VQ-VAE): shapes, straight-through gradients, codebook upkeep, overfitting."""

import math

import pytest
import torch

from ude_core.models.config import VQConfig, default_config, paper_config
from ude_core.models.vq import VQVAE, codebook_usage

D = 12


def tiny_vq(**kw) -> VQVAE:
    cfg = VQConfig(codebook_size=32, code_dim=16, width=48, depth=1, dec_layers=1, dec_heads=2, dec_ff=64,
                   restart_pool=256, **kw)
    return VQVAE(cfg, D)


def clips(n=2, frames=32):
    t = torch.linspace(0, 1, frames)
    return torch.stack([torch.stack([torch.sin(2 * math.pi * (k + 1) * t + j) for j in range(D)], -1)
                        for k in range(n)])


@pytest.mark.parametrize("make", [paper_config, default_config])
def test_shapes_of_both_presets(make):
    torch.manual_seed(0)
    cfg = make()
    vq = VQVAE(cfg.vq, cfg.frame_dim, cfg.downsample).eval()
    x = torch.randn(2, 32, cfg.frame_dim)
    with torch.no_grad():
        idx = vq.encode(x)
        assert idx.shape == (2, 8) and idx.dtype == torch.long
        assert int(idx.max()) < cfg.vq.codebook_size
        assert vq.decode(idx).shape == x.shape
        probs = torch.softmax(torch.randn(2, 8, cfg.vq.codebook_size), -1)
        assert vq.decode_soft(probs).shape == x.shape
        recon, losses, idx2 = vq(x)
    assert recon.shape == x.shape and torch.equal(idx, idx2)
    assert {"rec", "vel", "codebook", "commit", "loss"} <= set(losses)


def test_length_must_be_a_multiple_of_four():
    vq = tiny_vq()
    with pytest.raises(ValueError, match="multiple of 4"):
        vq.encode(torch.randn(1, 30, D))
    with pytest.raises(ValueError, match="out of range"):
        vq.decode(torch.tensor([[0, 32]]))


def test_decode_soft_of_one_hot_equals_decode():
    torch.manual_seed(0)
    vq = tiny_vq().eval()
    idx = torch.randint(0, 32, (2, 5))
    with torch.no_grad():
        hard = vq.decode(idx)
        soft = vq.decode_soft(torch.nn.functional.one_hot(idx, 32).float())
    assert torch.allclose(hard, soft, atol=1e-5)


def test_straight_through_gradient_reaches_the_encoder():
    torch.manual_seed(0)
    vq = tiny_vq()
    _, losses, _ = vq(clips())
    losses["rec"].backward()  # reconstruction alone: only the straight-through path links it to the encoder
    enc_grad = sum(p.grad.abs().sum() for p in vq.encoder.parameters() if p.grad is not None)
    assert enc_grad > 0
    # the codebook learns only from the codebook loss, not through the straight-through copy
    assert vq.quantizer.codebook.grad is None or vq.quantizer.codebook.grad.abs().sum() == 0


def test_decode_soft_passes_gradient_to_probabilities():
    vq = tiny_vq()
    logits = torch.randn(1, 4, 32, requires_grad=True)
    vq.decode_soft(logits.softmax(-1)).pow(2).sum().backward()
    assert logits.grad.abs().sum() > 0


def test_dead_code_restart_revives_unused_codes():
    torch.manual_seed(0)
    vq = tiny_vq().train()
    x = torch.randn(8, 32, D)
    _, _, idx = vq(x)  # tiny initial codes: almost every vector picks the same few
    before = codebook_usage(idx, 32)["num_used"]
    dead = int((vq.quantizer.usage == 0).sum())
    assert dead > 16
    restarted = vq.restart_dead_codes(generator=torch.Generator().manual_seed(0))
    assert restarted == dead
    assert int(vq.quantizer.usage.sum()) == 0  # counters restart with the codes
    with torch.no_grad():
        after = codebook_usage(vq.encode(x), 32)["num_used"]
    assert after > 2 * before
    # restarted codes sit on recent encoder outputs
    pool = vq.quantizer.pool[: int(vq.quantizer.pool_filled)]
    dist = torch.cdist(vq.quantizer.codebook.detach(), pool).min(1).values
    assert (dist < 0.05).sum() >= restarted


def test_restart_with_nothing_dead_changes_nothing():
    vq = tiny_vq().train()
    vq.quantizer.usage.fill_(5)
    book = vq.quantizer.codebook.detach().clone()
    assert vq.restart_dead_codes() == 0
    assert torch.equal(book, vq.quantizer.codebook)


def test_codebook_usage_numbers():
    u = codebook_usage(torch.tensor([[0, 1, 2, 3, 0, 1, 2, 3]]), 8)
    assert u["num_used"] == 4 and u["usage"] == pytest.approx(0.5) and u["perplexity"] == pytest.approx(4.0)
    assert codebook_usage(torch.zeros(10, dtype=torch.long), 8)["perplexity"] == pytest.approx(1.0)


def test_tiny_vq_overfits_two_clips():
    """Reconstruction MSE falls at least 100x in 300 Adam steps (about 3 s on 2 cores)."""
    torch.manual_seed(0)
    vq = tiny_vq().train()
    x = clips()
    opt = torch.optim.Adam(vq.parameters(), 2e-3)
    first = None
    for step in range(300):
        _, losses, _ = vq(x)
        first = first if first is not None else losses["rec"].item()
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        if step % 50 == 0:
            vq.restart_dead_codes()
    vq.eval()
    with torch.no_grad():
        final = torch.nn.functional.mse_loss(vq.decode(vq.encode(x)), x).item()
    assert final < first / 100, (first, final)


def test_root_weight_scales_the_root_channels_only():
    torch.manual_seed(0)
    plain, heavy = tiny_vq(), tiny_vq(root_weight=10.0)
    heavy.load_state_dict(plain.state_dict())  # the weights are not part of the state
    assert set(plain.state_dict()) == set(heavy.state_dict())
    x = clips()
    with torch.no_grad():
        recon, lp, _ = plain(x)
        _, lh, _ = heavy(x)
    err = (recon - x) ** 2
    root, rest = err[..., :3].sum(-1).mean(), err[..., 3:].sum(-1).mean()
    assert float(lp["rec"]) == pytest.approx(float((root + rest) / D), rel=1e-5)
    assert float(lh["rec"]) == pytest.approx(float((10 * root + rest) / D), rel=1e-5)
