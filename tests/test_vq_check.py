"""vq_check: real clips through the VQ, measured per kind."""

import numpy as np

from ude_core.models.bundle import init_bundle
from ude_research.eval import vq_check as vc
from test_eval import tiny_config, wave, write_dataset


def test_windows_cover_the_clip_in_multiples_of_the_downsampling():
    assert vc.windows(3, 160, 4) == []
    assert vc.windows(90, 160, 4) == [(0, 88)]
    assert vc.windows(320, 160, 4) == [(0, 160), (160, 320)]
    assert vc.windows(350, 160, 4) == [(0, 160), (160, 320), (190, 350)]  # the last ends at the end
    assert all((e - s) % 4 == 0 for s, e in vc.windows(351, 158, 4))


def test_a_wave_held_still_by_one_repeated_code_is_caught():
    real = wave(np.random.default_rng(0), 80).joints().astype(np.float64)
    held = np.repeat(real[:1], len(real), axis=0)  # the arm up, not waving
    row = vc.measure_window(real, held, np.full(20, 7), ["wave_right"], 20.0)
    s = vc.summarise([row])
    assert s["limb_ratio"] < 0.05 and s["repeated_tokens"] == 1.0
    # where the hand is cannot tell: the held arm is where the waving one starts
    assert row["kinds"]["wave_right"]["real"] == row["kinds"]["wave_right"]["vq"]
    same = vc.summarise([vc.measure_window(real, real, np.arange(20), ["wave_right"], 20.0)])
    assert same["limb_ratio"] == 1.0 and same["repeated_tokens"] == 0.0


def test_run_measures_every_window_of_the_chosen_splits(tmp_path, monkeypatch):
    data = write_dataset(tmp_path / "ds")
    init_bundle(tmp_path / "m", tiny_config(), seed=0)
    out = vc.run(data.root, tmp_path / "m", splits=("test",), window_seconds=2.0)
    test_clips = [c for c in data.split("test", audio=False)]
    assert out["clips"] == len(test_clips)
    expected = sum(len(vc.windows(c.length, 40, 4)) for c in test_clips)
    assert out["pooled"]["windows"] == expected
    assert set(out["labels"]) == {"synthetic"} and np.isfinite(out["limb_ratio_mean_of_labels"])
    assert "all windows" in vc.table(out)
    # a VQ that gave the frames back unchanged keeps every speed and measure
    monkeypatch.setattr(vc, "round_trip",
                        lambda vq, frames, mean, std, beats=None: (frames, np.arange(len(frames) // 4)))
    exact = vc.run(data.root, tmp_path / "m", splits=("test",), window_seconds=2.0)
    assert exact["limb_ratio_mean_of_labels"] == 1.0 and exact["pooled"]["repeated_tokens"] == 0.0
    # ... and every beat: its music pairs score as the real ones, whatever that score is
    b = exact["beats"]["walk_run"] if exact["beats"]["walk_run"]["windows"] else exact["beats"]["dance"]
    assert b["windows"] == sum(len(vc.windows(c.length, 40, 4)) for c in data.split("test", audio=True))
    assert b["bas_vq"] == b["bas_real"] and b["vq_over_random"] == b["real_over_random"]


def test_real_motion_on_the_beat_scores_above_its_random_control(tmp_path, monkeypatch):
    """The dataset's music clips slow on their music's beats: real BAS well above random,
    and a decoder that smears the timing (here: the frames shifted by 6 frames, 0.3 s) falls back."""
    data = write_dataset(tmp_path / "ds")
    init_bundle(tmp_path / "m", tiny_config(), seed=0)
    monkeypatch.setattr(vc, "round_trip",
                        lambda vq, frames, mean, std, beats=None: (np.roll(frames, 6, axis=0), np.arange(len(frames) // 4)))
    out = vc.run(data.root, tmp_path / "m", splits=("test",), window_seconds=4.0)
    b = [v for v in out["beats"].values() if v["windows"]][0]
    assert b["real_over_random"] > 1.5 and b["vq_over_random"] < b["real_over_random"] - 0.3
    assert "music pairs" in vc.table(out)
