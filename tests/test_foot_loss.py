"""The decoders' foot losses: differentiable joints equal the engine's own decoding, the
contact term sees a sliding planted foot and not a planted one, and `--decoder-only`
fine-tuning keeps every token while the decoder learns."""

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ude_core.motion.features import decode, encode
from ude_core.motion.motion import Motion
from ude_research.train.foot_loss import FOOT_JOINTS, foot_losses, joints_from_features


def _walk(n=48, speed=1.2, seed=0):
    """A body travelling forward with swinging legs, on the floor."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None] / 20.0
    poses = 0.05 * rng.standard_normal((1, 24, 3)) + np.zeros((n, 24, 3))
    poses[:, 0, 1] = 0.4  # heading turned, so the heading frame matters
    poses[:, 1, 0] = 0.4 * np.sin(2 * np.pi * t[:, 0])
    poses[:, 2, 0] = -0.4 * np.sin(2 * np.pi * t[:, 0])
    trans = np.zeros((n, 3))
    trans[:, 1] = 0.9
    trans[:, 2] = speed * t[:, 0]
    return Motion(20, trans, poses)


def test_joints_from_features_equal_the_engines_decoding():
    feats = encode(_walk(), "rot6d")
    want = decode(feats, "rot6d").joints()
    got = joints_from_features(torch.from_numpy(feats)[None].double())[0].numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)


def _planted(n=40):
    """Standing still with the left leg swinging: the right foot is planted throughout."""
    t = np.arange(n)[:, None] / 20.0
    poses = np.zeros((n, 24, 3))
    poses[:, 1, 0] = 0.6 * np.sin(2 * np.pi * t[:, 0])
    trans = np.zeros((n, 3))
    trans[:, 1] = 0.9
    return Motion(20, trans, poses)


def test_contact_term_sees_a_sliding_planted_foot():
    real = torch.from_numpy(encode(_planted(), "rot6d"))[None]
    mean, std = torch.zeros(147, dtype=real.dtype), torch.ones(147, dtype=real.dtype)
    same = foot_losses(real, real, mean, std, 20.0)
    assert float(same["contact_share"]) > 0.2  # the right foot, at least
    assert float(same["foot_contact"]) < 1e-8 and float(same["foot_vel"]) < 1e-8
    sliding = real.clone()
    sliding[..., 2] += 0.5 / 20  # the whole body glides forward at 0.5 m/s over planted feet
    slid = foot_losses(sliding, real, mean, std, 20.0)
    assert float(slid["foot_contact"]) == pytest.approx(0.25, rel=0.05)  # (0.5 m/s) ** 2
    assert float(slid["foot_vel"]) == pytest.approx(0.25, rel=0.05)
    sliding.requires_grad_(True)
    foot_losses(sliding, real, mean, std, 20.0)["foot_contact"].backward()
    assert float(sliding.grad[..., 2].abs().sum()) > 0  # the root's velocity is what it corrects


def test_foot_joints_are_ankles_and_toes():
    from ude_core.motion.skeleton import JOINT_NAMES

    assert [JOINT_NAMES[j] for j in FOOT_JOINTS] == ["L_Ankle", "L_Foot", "R_Ankle", "R_Foot"]


def test_decoder_only_fine_tune_keeps_the_tokens_and_trains_the_decoder(tmp_path):
    from safetensors.torch import load_file

    from test_train import make_dataset, opts, tiny_config
    from ude_core.errors import UDEError
    from ude_research.train import train as T

    data = tmp_path / "data"
    make_dataset(data)
    base = tiny_config()
    (tmp_path / "a.json").write_text(json.dumps(base.to_dict()))
    assert T.train(opts("vq", data, tmp_path / "first", config=str(tmp_path / "a.json"), steps=4))["finished"]
    with pytest.raises(UDEError, match="--init"):
        T.train(opts("vq", data, tmp_path / "x", config=str(tmp_path / "a.json"), steps=1, decoder_only=True))
    # a bundle's retrieval index stays: its tokens are still the VQ's
    from safetensors.torch import save_file

    from ude_core.models.bundle import _read_safetensors

    shutil.copytree(tmp_path / "first", tmp_path / "ft", ignore=shutil.ignore_patterns("train"))
    stats = {**_read_safetensors(tmp_path / "first/stats.safetensors"), "retrieval_lengths": torch.ones(3)}
    save_file(stats, str(tmp_path / "ft/stats.safetensors"))
    r = T.train(opts("vq", data, tmp_path / "ft", init=str(tmp_path / "first"), steps=6, val_every=3,
                     decoder_only=True, foot_weight=1.0))
    assert r["finished"]
    assert "retrieval_lengths" in _read_safetensors(tmp_path / "ft/stats.safetensors")
    before, after = load_file(str(tmp_path / "first/vq.safetensors")), load_file(str(tmp_path / "ft/vq.safetensors"))
    for k in before:
        if k.startswith(("encoder.", "quantizer.")):
            torch.testing.assert_close(after[k], before[k], atol=0, rtol=0)
    assert any(not torch.equal(after[k], before[k]) for k in before if k.startswith("decoder."))
    import csv

    with open(tmp_path / "ft/train/vq/log.csv", newline="") as f:
        logged = list(csv.DictReader(f))
    assert any(row["foot_contact"] for row in logged) and any(row["val_foot_contact"] for row in logged)
    # the DMD learns the same terms on its predicted x0
    assert T.train(opts("dmd", data, tmp_path / "ft", steps=4, foot_weight=1.0))["finished"]
    with open(tmp_path / "ft/train/dmd/log.csv", newline="") as f:
        assert any(row["foot_contact"] for row in csv.DictReader(f))
    shutil.rmtree(tmp_path / "first")


def test_padded_frames_do_not_count():
    real = torch.from_numpy(encode(_walk(40), "rot6d"))[None]
    mean, std = torch.zeros(147, dtype=real.dtype), torch.ones(147, dtype=real.dtype)
    recon = real.clone()
    recon[..., 2] += 0.3 / 20
    whole = foot_losses(recon, real, mean, std, 20.0)
    pad = torch.cat([recon, torch.zeros(1, 12, 147, dtype=real.dtype)], 1)
    pad_real = torch.cat([real, torch.zeros(1, 12, 147, dtype=real.dtype)], 1)
    mask = torch.arange(52)[None] < 40
    padded = foot_losses(pad, pad_real, mean, std, 20.0, mask)
    for k in whole:
        assert float(padded[k]) == pytest.approx(float(whole[k]), rel=1e-6)
