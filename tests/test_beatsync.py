"""Beat sync: tempo plan, stretched features, beat snapping, and the pipeline with it."""

import numpy as np
import pytest

from ude_core import beatsync
from ude_core.audio import BEAT_COLUMN, ONSET_COLUMN, TEMPOGRAM_COLUMNS
from ude_core.job import Options, Segment, parse_job_text
from ude_core.motion import KIND_AUDIO, KIND_TEXT, Motion
from ude_core.music import motion_bas, motion_beat_times, natural_tempo
from test_pipeline import model_dir, pipe, song  # noqa: F401  (shared fixtures: a random model, 10.5 s of 120 BPM)


def grid(bpm, seconds, offset=0.0):
    return np.arange(offset, seconds, 60.0 / bpm)


@pytest.mark.parametrize("bpm, ratio, scale", [(120, 1.0, 1.2), (100, 1.0, 1.0), (80, 1.0, 0.8),
                                               (180, 2.0, 0.9), (50, 0.5, 1.0)])
def test_plan_keeps_the_motion_pace_nearest_the_models(bpm, ratio, scale):
    p = beatsync.plan(grid(bpm, 20.0), model_bpm=100.0)
    assert p.ratio == ratio and p.scale == pytest.approx(scale, rel=1e-6)
    assert p.music_bpm == pytest.approx(bpm) and p.motion_bpm == pytest.approx(bpm / ratio)


def test_plan_needs_a_tempo():
    assert beatsync.plan([1.0, 2.0], 100.0) is None
    assert beatsync.plan([], 100.0) is None


def test_stretched_features_move_the_beats_and_recompute_the_tempogram():
    n = 600
    raw = np.zeros((n, 438), np.float32)
    raw[:, 0] = np.arange(n)  # a ramp stays a ramp, at the new rate
    raw[::30, BEAT_COLUMN] = 1.0  # 120 BPM
    raw[::30, ONSET_COLUMN] = 1.0
    out = beatsync.stretch_features(raw, 1.5)
    assert out.shape == (900, 438)
    np.testing.assert_allclose(out[:, 0], np.minimum(np.arange(900) / 1.5, n - 1), atol=1e-4)
    assert set(out[:, BEAT_COLUMN].tolist()) == {0.0, 1.0}
    np.testing.assert_array_equal(np.flatnonzero(out[:, BEAT_COLUMN]), np.arange(0, 900, 45))
    # the tempogram's peak lag follows the onsets' new period (45 frames, not 30)
    lag = np.argmax(out[450, TEMPOGRAM_COLUMNS][10:60]) + 10
    assert lag == 45
    np.testing.assert_array_equal(beatsync.stretch_features(raw, 1.0), raw)


def test_snap_moves_beats_onto_the_music_and_keeps_the_ends():
    music = grid(120, 10.0, offset=0.25)
    motion = music + 0.1  # late by a fifth of a beat
    src, dst = beatsync.snap(motion, music, 10.0)
    assert src[0] == dst[0] == 0.0 and src[-1] == dst[-1] == 10.0
    assert np.all(np.diff(src) > 0) and np.all(np.diff(dst) > 0)
    inner = dst[1:-1]
    assert len(inner) >= len(music) - 2 and np.all(np.isin(inner, music))
    np.testing.assert_allclose(src[1:-1] - inner, 0.1)
    steps = np.diff(dst) / np.diff(src)
    assert steps.max() <= 1.25 + 1e-9 and steps.min() >= 1 / 1.25 - 1e-9


def test_snap_leaves_beats_it_cannot_reach():
    src, dst = beatsync.snap([5.0], [2.0, 8.0], 10.0)  # the nearest beat is 3 s away: too far a stretch
    assert src.tolist() == [0.0, 10.0] and dst.tolist() == [0.0, 10.0]


def swaying(seconds, bpm, fps=20.0, phase=0.0):
    """A body swaying side to side: one speed minimum (a kinematic beat) per 60 / bpm s."""
    t = np.arange(int(round(seconds * fps))) / fps
    trans = np.zeros((len(t), 3), np.float32)
    trans[:, 0] = 0.2 * np.sin(np.pi * bpm / 60.0 * t + phase)
    trans[:, 1] = 0.9
    return Motion(fps, trans, np.zeros((len(t), 24, 3), np.float32))


def test_sync_span_plays_the_motion_at_the_music_tempo_on_its_beats():
    music = grid(120, 12.0, offset=0.2)
    sync = beatsync.plan(music, model_bpm=100.0)
    assert sync.scale == pytest.approx(1.2)
    model = swaying(12.0 * 1.2, 100.0, phase=0.7)  # its own pace, 1.2 times as long
    before = beatsync._resize(model, 240)
    out = beatsync.sync_span(model, 240, sync)
    assert out.num_frames == 240 and out.fps == 20.0
    assert natural_tempo(motion_beat_times(out)) == pytest.approx(120.0, rel=0.05)
    assert motion_bas(out, music) > motion_bas(before, music) + 0.2
    assert motion_bas(out, music) > 0.8
    np.testing.assert_allclose(out.trans[0], model.trans[0], atol=1e-6)  # the ends stay: chains meet
    np.testing.assert_allclose(out.trans[-1], model.trans[-1], atol=1e-6)


def test_apply_syncs_only_audio_spans():
    text = swaying(2.0, 90.0)
    audio = swaying(6.0, 100.0, phase=0.3)
    whole = Motion(20.0, np.concatenate([text.trans, audio.trans]), np.concatenate([text.poses, audio.poses]))
    sync = beatsync.plan(grid(120, 5.0, 0.1), 100.0)
    out = beatsync.apply(whole, [(0, 40, 40, None), (40, 160, 100, sync)])
    assert out.num_frames == 140
    np.testing.assert_array_equal(out.trans[:40], text.trans)
    np.testing.assert_allclose(out.trans[40], audio.trans[0], atol=1e-6)


def test_pipeline_beat_sync_keeps_the_musics_length(pipe, song):
    segs = [Segment("text", prompt="a person waves", seconds=1.0), Segment("audio", path=str(song))]
    (plain,) = pipe.generate(segs, Options(seed=3, beat_sync=False))
    (synced,) = pipe.generate(segs, Options(seed=3))
    frames = int(10.5 * 60) // 12 * 4
    for m in (plain, synced):
        assert m.num_frames == 20 + frames
        assert m.segments.tolist() == [[0, 20, KIND_TEXT], [20, 20 + frames, KIND_AUDIO]]
    # 120 BPM against the random model's assumed 100: 1.2 times the tokens, played faster
    assert len(plain.tokens) == 5 + frames // 4 and len(synced.tokens) == 5 + round(10.5 * 60 * 1.2) // 12
    np.testing.assert_array_equal(plain.tokens[:5], synced.tokens[:5])
    assert not np.array_equal(plain.tokens[5:45], synced.tokens[5:45])  # it heard slower music


def test_beat_sync_option_in_jobs_and_validation(tmp_path):
    (job,) = parse_job_text('beat_sync = false\n[[segments]]\nkind = "text"\nprompt = "x"\nseconds = 1\n',
                            tmp_path)
    assert job.options.beat_sync is False
    with pytest.raises(Exception, match="beat_sync"):
        parse_job_text('beat_sync = 1\n[[segments]]\nkind = "text"\nprompt = "x"\nseconds = 1\n', tmp_path)


def test_cli_switch():
    import argparse

    from ude_core.cli import add_generate_arguments, options_from_args

    parser = argparse.ArgumentParser()
    add_generate_arguments(parser)
    assert options_from_args(parser.parse_args(["--audio", "x.wav"])).beat_sync is True
    assert options_from_args(parser.parse_args(["--audio", "x.wav", "--no-beat-sync"])).beat_sync is False
    assert options_from_args(parser.parse_args(["--audio", "x.wav"]), Options(beat_sync=False)).beat_sync is False
