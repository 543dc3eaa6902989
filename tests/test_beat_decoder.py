"""A VQ decoder that hears the beats: the per-frame beat features, the decoder starting as
the one it was fine-tuned from, the pipeline handing it the music's beats (and text none),
and the decoder-only fine-tune that teaches it."""

import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ude_core.errors import UDEError
from ude_core.models.bundle import build_module, init_bundle
from ude_core.models.config import FRAME_BEAT_DIMS, UDEConfig, default_config
from ude_core.models.vq import frame_beats


def beat_config(cfg=None) -> UDEConfig:
    cfg = cfg or default_config()
    return dataclasses.replace(cfg, vq=dataclasses.replace(cfg.vq, beat_dims=FRAME_BEAT_DIMS))


def test_frame_beats_mark_the_beats_and_their_side():
    f = frame_beats([10.0, 20.0, 30.5], 40)
    assert f.shape == (40, FRAME_BEAT_DIMS)
    assert f[10, 2] == pytest.approx(1.0) and f[20, 2] == pytest.approx(1.0)
    assert f[10, 0] == pytest.approx(0.0, abs=1e-6) and f[10, 1] == pytest.approx(1.0)  # phase 0 on a beat
    assert f[15, 1] == pytest.approx(-1.0, abs=1e-6)  # half way between beats
    assert f[30, 3] < 0 < f[31, 3]  # the beat at 30.5 lies after frame 30 and before 31
    assert f[30, 2] == pytest.approx(np.exp(-0.125))
    assert f[5, 2] < 1e-5 and f[5, 1] == pytest.approx(-1.0, abs=0.01)  # phase carried on before the first beat
    np.testing.assert_array_equal(frame_beats([12.0], 40), 0)  # one beat: no tempo to follow
    np.testing.assert_array_equal(frame_beats([], 40), 0)


def test_config_refuses_other_beat_sizes():
    cfg = default_config().to_dict()
    cfg["vq"]["beat_dims"] = 3
    with pytest.raises(UDEError, match="beat_dims"):
        UDEConfig.from_dict(cfg)


def test_decoder_starts_as_it_was_and_then_hears_the_beats():
    torch.manual_seed(0)
    plain, hearing = build_module("vq", default_config()).eval(), build_module("vq", beat_config()).eval()
    missing = hearing.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert sorted(missing) == ["decoder.beats.bias", "decoder.beats.weight"]
    idx = torch.randint(0, 512, (2, 10))
    beats = torch.from_numpy(frame_beats([3.0, 15.0, 27.0], 40))[None].expand(2, -1, -1)
    with torch.no_grad():
        base = plain.decode(idx)
        torch.testing.assert_close(hearing.decode(idx, beats), base)  # zero at first
        torch.testing.assert_close(plain.decode(idx, beats), base)  # a decoder without beats ignores them
        hearing.decoder.beats.weight.normal_()
        assert not torch.allclose(hearing.decode(idx, beats), base)
        torch.testing.assert_close(hearing.decode(idx), base)  # no beats given: as before
    with pytest.raises(ValueError, match="decoder beats"):
        hearing.decode(idx, beats[:, :20])


def test_pipeline_gives_the_decoder_music_beats_and_text_none(tmp_path, pulse_song, monkeypatch):
    from ude_core.conditions.audio import features_from_file, music_beats
    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import UDEPipeline

    init_bundle(tmp_path / "m", beat_config(), seed=0)
    pipe = UDEPipeline.load(tmp_path / "m")
    seen = []
    original = pipe.bundle.vq.decode

    def spy(idx, beats=None):
        seen.append(None if beats is None else beats.clone())
        return original(idx, beats)

    monkeypatch.setattr(pipe.bundle.vq, "decode", spy)
    song = pulse_song(6.0)
    (m,) = pipe.generate([Segment("text", prompt="a person waves", seconds=2.0),
                          Segment("audio", path=str(song), start=0.0, end=4.0)],
                         Options(seed=1, beat_sync=False, beat_joins=False, drafts=1, cleanup=False))
    beats = [b for b in seen if b is not None]
    assert beats, "the decoder was never given the beats"
    b = beats[-1][0].numpy()
    assert b.shape == (m.num_frames, FRAME_BEAT_DIMS)
    np.testing.assert_array_equal(b[:40], 0)  # the text segment
    raw = features_from_file(song, 0.0, 4.0)  # the range the segment asked for
    want = frame_beats(music_beats(raw) / 3.0, 80)
    assert want[:, 2].max() > 0.9  # the song has beats there
    np.testing.assert_allclose(b[40:], want, atol=1e-6)


def test_speed_loss_is_zero_for_the_real_speed_and_sees_a_slower_body():
    from ude_core.motion.features import encode
    from ude_core.motion.motion import Motion
    from ude_research.train.vq_stage import speed_loss

    n = 40
    t = np.arange(n)[:, None] / 20.0
    poses = np.zeros((n, 24, 3))
    poses[:, 16, 2] = 0.8 * np.sin(2 * np.pi * t[:, 0])  # an arm swinging
    trans = np.zeros((n, 3))
    trans[:, 1] = 0.9
    real = torch.from_numpy(encode(Motion(20, trans, poses), "rot6d")).float()[None]
    still = poses.copy()
    still[:, 16, 2] *= 0.5  # the same swing, half as wide
    slow = torch.from_numpy(encode(Motion(20, trans, still), "rot6d")).float()[None]
    mean, std = torch.zeros(147), torch.ones(147)
    assert float(speed_loss(real, real, mean, std, 20.0)) < 1e-10
    slow.requires_grad_(True)
    loss = speed_loss(slow, real, mean, std, 20.0)
    assert float(loss.detach()) > 1e-4
    loss.backward()
    assert float(slow.grad.abs().sum()) > 0


def test_decoder_only_fine_tune_learns_the_beats(tmp_path):
    from safetensors.torch import load_file

    from test_train import make_dataset, opts, tiny_config
    from ude_research.train import train as T

    data = tmp_path / "data"
    make_dataset(data)
    (tmp_path / "a.json").write_text(json.dumps(tiny_config().to_dict()))
    assert T.train(opts("vq", data, tmp_path / "first", config=str(tmp_path / "a.json"), steps=3))["finished"]
    shutil.copytree(tmp_path / "first", tmp_path / "ft", ignore=shutil.ignore_patterns("train"))
    doc = json.loads((tmp_path / "ft/config.json").read_text())
    doc["config"]["vq"]["beat_dims"] = FRAME_BEAT_DIMS
    (tmp_path / "ft/config.json").write_text(json.dumps(doc))
    r = T.train(opts("vq", data, tmp_path / "ft", init=str(tmp_path / "first"), steps=4,
                     decoder_only=True, speed_weight=1.0))
    assert r["finished"]
    before, after = load_file(str(tmp_path / "first/vq.safetensors")), load_file(str(tmp_path / "ft/vq.safetensors"))
    for k in before:
        if k.startswith(("encoder.", "quantizer.")):
            torch.testing.assert_close(after[k], before[k], atol=0, rtol=0)
    assert float(after["decoder.beats.weight"].abs().sum()) > 0  # it learnt from the music windows
    with open(tmp_path / "ft/train/vq/log.csv", newline="") as f:
        assert any(row["speed"] for row in csv.DictReader(f))


def test_beat_hearing_config_needs_music_pairs(tmp_path):
    from test_train import make_dataset, opts, tiny_config
    from ude_research.data.dataset import MotionDataset
    from ude_research.train import train as T

    data = tmp_path / "data"
    make_dataset(data)
    ds = MotionDataset.load(data)
    for c in ds.clips:
        c.audio_start = -1
    MotionDataset.save(tmp_path / "silent", ds.clips, np.asarray(ds.motion), None)
    (tmp_path / "b.json").write_text(json.dumps(beat_config(tiny_config()).to_dict()))
    with pytest.raises(UDEError, match="no music pair"):
        T.train(opts("vq", tmp_path / "silent", tmp_path / "x", config=str(tmp_path / "b.json"), steps=1))


def test_utt_beat_loss_decodes_music_windows_with_their_beats(tmp_path, monkeypatch):
    from test_train import make_dataset, opts, tiny_config
    from ude_core.conditions import text
    from ude_core.models.vq import VQVAE
    from ude_research.train import train as T

    data = tmp_path / "data"
    make_dataset(data)
    (tmp_path / "b.json").write_text(json.dumps(beat_config(tiny_config()).to_dict()))
    out = tmp_path / "m"
    assert T.train(opts("vq", data, out, config=str(tmp_path / "b.json"), steps=1))["finished"]
    heard, original = [], VQVAE.decode_soft

    def spy(self, probs, beats=None):
        heard.append(None if beats is None else beats.detach().clone())
        return original(self, probs, beats)

    monkeypatch.setattr(VQVAE, "decode_soft", spy)
    assert T.train(opts("utt", data, out, steps=3, adv=False, audio_ratio=1.0, beat_weight=1.0,
                        text_encoder=text.MiniLMEncoder()))["finished"]
    assert heard and all(b is not None and b.shape[-1] == FRAME_BEAT_DIMS for b in heard)
    assert all(float(b[..., 2].max()) > 0.6 for b in heard)  # a bump on the beats of the window's music
