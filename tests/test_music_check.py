"""music_check's pieces on toy data: no dataset, no trained model."""

from __future__ import annotations

import inspect
import zlib

import numpy as np
import pytest

from ude_research.eval import music_check as mc

FPS = 20.0


def _beating(seconds: float, period: float, fps: float = FPS) -> tuple[np.ndarray, np.ndarray]:
    """Joints (T, 24, 3) swinging so the mean joint speed dips every `period` seconds (at
    period / 2 + k * period), and those dip times as 60 fps frames."""
    t = np.arange(int(seconds * fps)) / fps
    rest = np.random.default_rng(0).normal(0, 0.3, (24, 3))
    x = 0.3 * np.sin(np.pi * t / period)  # speed ~ |cos|: zero at period/2 + k*period
    j = np.repeat(rest[None], len(t), 0)
    j[:, :, 0] += x[:, None]
    beats = np.arange(period / 2, seconds - 1 / fps, period)
    return j, beats * 60.0


def test_random_beat_control_scores_below_the_true_beats():
    j, beats = _beating(12.0, 0.5)
    mb = mc.kinematic_beat_frames(j, FPS)
    frames = len(mc.resample_joints(j, FPS, 60))
    true = mc.bas_frames(mb, beats, frames)
    control = mc.random_beat_bas(j, FPS, len(beats))
    assert true > 0.9
    assert control < 0.7 and true > 1.5 * control
    # fixed seed: the same control every time; another seed another draw
    assert mc.random_beat_bas(j, FPS, len(beats)) == control
    assert mc.random_beat_bas(j, FPS, len(beats), seed=[1, 2]) != control
    assert mc.random_beat_bas(j, FPS, 0) is None


def test_measure_on_a_toy_song():
    j, beats = _beating(12.0, 0.5)  # 120 beats per minute
    song = {"index": 0, "bpm": 120.0, "tracked_bpm": 120.0, "beats": beats.tolist()}
    other = {"index": 1, "bpm": 77.0, "beats": (np.arange(0.2, 11.9, 60 / 77.0) * 60).tolist()}
    r = mc.measure(j, FPS, song, other)
    assert r["on_tempo"] and r["on_tempo_tracked"]
    assert abs(r["pace_bpm"] - 120) < 2
    assert r["bas"] > r["bas_random"] and r["bas"] > r["bas_other_song"]
    assert r["travel"]["displacement"] < 0.7  # swings in place
    s = mc.summarise([r, r])
    assert s["samples"] == 2 and s["pace_on_tempo"] == 1.0 and s["bas_over_random"] > 1.5
    assert s["off_tempo"] == []
    assert r["beat_dip"] < 0.6 < r["beat_dip_random"]  # still on its beats, moving between them
    assert s["beat_dip"] == pytest.approx(r["beat_dip"])


def test_beat_dip_sees_the_beat_apart_from_the_bas():
    j, beats = _beating(12.0, 0.5)
    on, rnd = mc.beat_dip(j, FPS, beats)
    late, _ = mc.beat_dip(j, FPS, beats + 15)  # a quarter of a beat late (60 fps frames)
    assert on < 0.3 and late > on + 0.3 and rnd > on + 0.3
    assert mc.beat_dip(mc.resample_joints(j, FPS, 60.0), 60.0, beats)[0] == pytest.approx(on, abs=0.05)
    assert mc.beat_dip(j, FPS, beats[:1]) == (None, None)


def test_on_tempo_is_octave_folded_within_ten_percent():
    assert mc.on_tempo(120, 120) and mc.on_tempo(60, 120) and mc.on_tempo(240, 120)
    assert mc.on_tempo(120 * 1.09, 120) and mc.on_tempo(60 / 1.09, 120)
    assert not mc.on_tempo(120 * 1.12, 120) and not mc.on_tempo(240 * 1.12, 120)
    assert not mc.on_tempo(180, 120)  # 3/2 is not an octave
    assert not mc.on_tempo(480, 120)  # only half, same and double (behaviour_check.RATIOS)
    assert not mc.on_tempo(None, 120) and not mc.on_tempo(0.0, 120) and not mc.on_tempo(100, 0)


def test_travel_of_synthetic_root_paths():
    t = np.arange(121) / FPS  # 6 s
    line = np.stack([0.5 * t, np.full_like(t, 0.9), 0.5 * t], 1)  # (T, 3), Y up, 0.707 m/s
    tr = mc.travel(line, FPS)
    assert tr["seconds"] == pytest.approx(6.0)
    assert tr["displacement"] == pytest.approx(np.hypot(3, 3), abs=1e-3)
    assert tr["path"] == pytest.approx(np.hypot(3, 3), abs=1e-3)
    assert tr["displacement_per_12s"] == pytest.approx(2 * np.hypot(3, 3), abs=1e-3)
    circle = np.stack([np.cos(2 * np.pi * t / 6), np.sin(2 * np.pi * t / 6)], 1)  # (T, 2), r = 1, once round
    tc = mc.travel(circle, FPS)
    assert tc["displacement"] == pytest.approx(0.0, abs=1e-6)
    assert tc["path"] == pytest.approx(2 * np.pi, rel=1e-3)
    assert tc["path_per_12s"] == pytest.approx(4 * np.pi, rel=1e-3)
    with pytest.raises(ValueError):
        mc.travel(np.zeros((5, 4)), FPS)


def test_body_speed_and_prompt_properties():
    j, _ = _beating(12.0, 0.5)
    j[:, 0] = j[:, 0] * 0 + [0, 0.9, 0]  # a fixed pelvis: everything else moves relative to it
    bs = mc.body_speed(j, FPS)
    assert bs["arms"] > 0.3 and bs["legs"] > 0.3
    still = np.zeros((240, 24, 3))
    assert mc.body_speed(still, FPS) == {"arms": 0.0, "legs": 0.0, "all": 0.0}
    song = {"index": 0, "bpm": 120.0, "beats": [30.0, 60.0]}
    r = mc.measure(still, FPS, song)
    assert mc.PROPERTIES["stays"][0](r) and mc.PROPERTIES["feet_stay"][0](r)
    assert not mc.PROPERTIES["travels"][0](r)
    assert set(mc.PROMPTS.values()) <= set(mc.PROPERTIES)


def test_seed_space_never_overlaps_the_build():
    plan = mc.song_plan(1000)
    seeds = [s["seed"] for s in plan]
    assert len(set(seeds)) == len(seeds)
    assert min(seeds) >= mc.BUILD_SEED_BOUND == 2 ** 31
    # the build's pair seeds (data/build.py) for a sample of names and build seeds
    for cfg_seed in (0, 1, 7, 2 ** 40):
        for name in ("bandai_dataset-2_dance-long_normal_001", "cmu_05_02", "x_mirror"):
            for v in range(8):
                s = (cfg_seed * 1_000_003 + zlib.crc32(f"{name}/{v}".encode())) % 2 ** 31
                assert s < mc.BUILD_SEED_BOUND
                # pair_with_music renders with a seed drawn below 2**31 from that pair seed
                assert int(np.random.default_rng(s).integers(2 ** 31)) < mc.BUILD_SEED_BOUND
    # guard: the bounds this relies on are still in the build's code
    from ude_research.data import build, music_pairs
    assert "% 2 ** 31" in inspect.getsource(build)
    assert "rng.integers(2 ** 31)" in inspect.getsource(music_pairs.pair_with_music)


def test_song_plan_and_writing(tmp_path):
    from ude_research.data.music_synth import GENRES

    plan = mc.song_plan(12)
    bpms = [s["bpm"] for s in plan]
    assert bpms[0] == 70 and bpms[-1] == 170 and np.allclose(np.diff(bpms), 100 / 11, atol=1e-3)
    assert {s["genre"] for s in plan} == set(GENRES)
    assert [s["genre"] for s in plan[:len(GENRES)]] == sorted(GENRES)
    small = mc.song_plan(3, seconds=2.0)
    assert [s["bpm"] for s in small] == [70.0, 120.0, 170.0]
    rows = mc.write_songs(small, tmp_path, detect=False)
    import soundfile as sf

    for r in rows:
        data, rate = sf.read(r["path"])
        assert len(data) == pytest.approx(2.0 * rate, abs=2) and np.abs(data).max() > 0.1
        assert r["true_beats"] and r["key"]
    assert len({open(r["path"], "rb").read() for r in rows}) == 3
    assert mc.song_plan(1)[0]["bpm"] == 120.0


def test_table_from_toy_records():
    j, beats = _beating(12.0, 0.5)
    song = {"index": 0, "bpm": 120.0, "tracked_bpm": 120.0, "beats": beats.tolist(), "genre": "swing"}
    rec = dict(mc.measure(j, FPS, song), song=0, bpm=120.0, sample=0, read="dance-short")
    real = {"clips": 1, "displacement_per_12s": {"max": 2.0, "p95": 2.0, "median": 1.0},
            "path_per_12s": {"max": 30.0, "p95": 30.0, "median": 10.0},
            "body_speed": {p: {"mean": 0.8, "p5": 0.0, "p95": 5.0} for p in ("arms", "legs", "all")}}
    modes = {m: mc.summarise([rec], real) for m in mc.MODES}
    prompts = {p: mc.summarise_prompt([rec], prop) for p, prop in mc.PROMPTS.items()}
    result = {"songs": [dict(song, seed=mc.SEED_BASE)], "samples_per_song": 1, "seconds": 12.0, "modes": modes,
              "prompts": prompts, "real_dance": real,
              "timing": {"total_s": 1, "songs_s": 0, "generation_s": 0, "read_s": 0}, "notes": []}
    result["targets"] = mc.targets(result)
    assert modes["beat_sync"]["read_as_dance"] == 1.0 and modes["beat_sync"]["within_real_travel"] == 1.0
    result["real_pairs"] = {"dance": mc.summarise([rec])}
    text = mc.table(result)
    assert "pace on tempo" in text and "wall time" in text and "a robot dances stiffly" in text
    assert "pairs dance" in text and "beat dip" in text
    result["prompts"] = "unsupported by this model"
    result["targets"] = mc.targets(result)
    assert "unsupported by this model" in mc.table(result)


def test_real_pairs_measure_each_pair_against_its_own_music(monkeypatch):
    from types import SimpleNamespace

    from ude_core.conditions.audio import BEAT_COLUMN
    from ude_research.eval import retrieval_model

    j, beats = _beating(8.0, 0.5)  # dips at 120 BPM, in step with beats 0.25 + k * 0.5 s

    def pair(name, content, on_beat, mirrored=False, split="test"):
        feats = np.zeros((len(j) * 3, 438), np.float32)
        b = beats if on_beat else beats + 9  # off the beat: the tracked beats move by 0.15 s
        feats[np.rint(b).astype(int), BEAT_COLUMN] = 1.0
        return SimpleNamespace(name=name, split=split, length=len(j), has_audio=True, feats=feats,
                               tags={"content": content, "mirrored": mirrored, "music": {"bpm": 120.0}})

    clips = [pair("dance", "dance-long", True), pair("walk", "walk", False),
             pair("mirror", "dance-long", True, mirrored=True), pair("dance2", "dance-short", True, split="train")]
    ds = SimpleNamespace(split=lambda s, audio=None: [c for c in clips if c.split == s],
                         clip_audio=lambda c: c.feats)
    monkeypatch.setattr(retrieval_model, "dataset_joints", lambda ds, c: j)
    out = mc.real_pairs(ds, 12.0)
    assert [r["clip"] for r in out["dance"]] == ["dance2", "dance"]  # every split, the mirror left out
    assert [r["clip"] for r in out["walk_run"]] == ["walk"]
    on, off = out["dance"][0], out["walk_run"][0]
    assert on["on_tempo"] and on["bas"] > 0.9 and on["bas"] > 1.5 * on["bas_random"]
    assert off["on_tempo"] and off["bas"] < on["bas"]  # same pace, beats elsewhere
