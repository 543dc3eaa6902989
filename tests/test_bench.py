"""`ude bench` and the speed-ups it measures: each fast path gives what the slow one gives."""

import json

import librosa
import numpy as np
import pytest
import torch

from ude_core.conditions import audio as au
from ude_research import bench
from ude_core.models.bundle import Bundle, build_modules
from ude_core.cli import main
from ude_core.models.config import MATEConfig, UTTConfig
from ude_core.inference.job import Options, Segment
from ude_core.models.mate import MATE
from ude_core.inference.pipeline import UDEPipeline
from ude_core.models.utt import UTT, audio_slots


@pytest.fixture(scope="module")
def song(tmp_path_factory):
    return bench.write_song(tmp_path_factory.mktemp("audio") / "song.wav", 9.5)


@pytest.mark.parametrize("aligned", [False, True])
def test_condition_cache_samples_what_the_full_recomputation_samples(aligned):
    torch.manual_seed(0)
    mate = MATE(MATEConfig(width=32, heads=2, ff=64, layers=1), text_dim=16).eval()
    utt = UTT(UTTConfig(width=32, heads=2, layers=3, noise_dim=8, aligned_audio=aligned), 50, 32).eval()
    if aligned:  # starts at zero; make it count
        torch.nn.init.normal_(utt.slot_proj.weight, 0.0, 0.1)
    with torch.inference_mode():
        glob, seq, mask = mate(torch.randn(3, 480, 438), None, "audio")
        z, tokens, slots = utt.draw_noise(3), torch.randint(0, 50, (3, 32)), audio_slots(seq, 12)
        want = utt.sample(glob, seq, mask, 8, prefix=tokens, z=z, slots=slots, use_cache=False,
                          generator=torch.Generator().manual_seed(1))
        caches, cond_mask = utt.condition_cache(glob, seq, mask, z)
        got = utt.sample_after(caches, cond_mask, 8, prefix=tokens, slots=slots,
                               generator=torch.Generator().manual_seed(1))
    assert torch.equal(got, want)
    assert not torch.equal(got[0, 32:], got[1, 32:])  # the windows really differ


@pytest.fixture(scope="module", params=["default", "paper"])
def tiny_pipe(request):
    torch.manual_seed(0)
    cfg = bench.tiny_config(request.param)
    pipe = UDEPipeline(Bundle(None, cfg, build_modules(cfg), {}))
    if pipe.bundle.utt.slot_proj is not None:
        torch.nn.init.normal_(pipe.bundle.utt.slot_proj.weight, 0.0, 0.1)
    return pipe


def test_fast_paths_give_the_reference_recomputation_s_motion(tiny_pipe, song):
    """KV-cache, batched windows and reused features against the authors' way of computing:
    text then music (the 8-token prefix), two samples, the same seed."""
    segs = [Segment("text", prompt="a person waves", seconds=2.0), Segment("audio", path=str(song))]
    runs = {}
    for recompute in (True, False, False):  # the second fast run reuses the song's features
        tiny_pipe.recompute = recompute
        runs.setdefault(recompute, []).append(  # without beat sync: the authors' work, token for token
            tiny_pipe.generate(segs, Options(seed=5, samples=2, top_k=20, beat_sync=False, beat_joins=False)))
    tiny_pipe.recompute = False
    ref = runs[True][0]
    assert len(ref[0].tokens) == 10 + int(9.5 * 60) // 12  # the window slid
    assert not np.array_equal(ref[0].tokens, ref[1].tokens)
    for fast in runs[False]:
        for a, b in zip(fast, ref):
            assert np.array_equal(a.tokens, b.tokens)
            np.testing.assert_allclose(a.poses, b.poses, atol=1e-5)
            np.testing.assert_allclose(a.trans, b.trans, atol=1e-5)


def test_features_are_reused_only_for_the_same_file_and_range(tiny_pipe, song, monkeypatch):
    calls = []
    original = au.features_from_file
    monkeypatch.setattr(au, "features_from_file", lambda *a, **k: calls.append(a) or original(*a, **k))
    tiny_pipe._last_features = (None, None)
    for end in (None, None, 9.0, 9.0, None):
        tiny_pipe.generate([Segment("audio", path=str(song), end=end)])
    assert len(calls) == 3


@pytest.mark.parametrize("seconds", [0.1, 3.0])
def test_fast_hpss_is_librosa_s_bit_for_bit(seconds):
    rng = np.random.default_rng(0)
    t = np.arange(int(seconds * au.SAMPLE_RATE)) / au.SAMPLE_RATE
    y = (0.3 * np.sin(2 * np.pi * 440 * t) * (np.sin(2 * np.pi * 2 * t) > 0) +
         0.05 * rng.standard_normal(len(t))).astype(np.float32)
    for got, want in zip(au._hpss(y), librosa.effects.hpss(y)):
        assert got.dtype == want.dtype and np.array_equal(got, want)


@pytest.fixture(scope="module")
def quick():
    return bench.run(bench.BenchOptions(quick=True, blender=False, long_song_seconds=0), say=lambda line: None)


def test_quick_bench_measures_every_figure(quick):
    assert quick["quick"] and quick["machine"]["cpu_count"] >= 1 and len(quick["machine"]["load_average"]) == 3
    for name in ("default", "paper"):
        m = quick["models"][name]
        for key in ("text_encoding", "utt_40_tokens_cached", "utt_40_tokens_uncached", "vq_decode_8s",
                    "dmd_ddpm1000_8s", "dmd_ddim50_8s", "dmd_ddim20_8s", "dmd_ddim10_8s", "text_8s_vq",
                    "text_8s_dmd_ddim20", "audio_30s_vq", "audio_30s_vq_reference"):
            assert m[key] > 0 and m["cpu_seconds"][key] > 0, (name, key)
        assert m["kv_cache_tokens_identical"]
        assert m["audio_30s_vq_matches_reference"]["tokens_identical"]
        assert m["text_8s_vq_matches_reference"]["max_pose_difference"] < 1e-5
    assert quick["audio_features"]["per_minute"] > 0
    s = quick["startup"]  # whole processes, beside `import torch` in the same run
    assert "error" not in s, s
    # (no ordering of the times: one run each here, and a loaded machine swaps them)
    assert min(s["import_torch"], s["generate_text_8s"], s["generate_audio_30s"]) > 0
    assert s["generate_text_8s_over_torch"] == round(s["generate_text_8s"] / s["import_torch"], 2)
    assert quick["published_reference"]["audio_30s_vq"] == 57.0
    met = {t["target"]: t["met"] for t in quick["targets"]}
    assert met["default: reference and fast paths give the same tokens"] is True
    assert "default: 30 s audio->motion, VQ, the authors' token-by-token window" in met


def test_bench_command_prints_the_table_and_writes_json(quick, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(bench, "run", lambda opts, say: quick)
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| 8 s text->motion, VQ |" in printed and "authors' release" in printed and "load average" in printed
    assert json.loads(out.read_text())["models"].keys() == {"default", "paper"}
