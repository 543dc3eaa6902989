"""Beat sync: tempo plan, stretched features, beat snapping, and the pipeline with it."""

import numpy as np
import pytest

from ude_core.post import beatsync
from ude_core.conditions.audio import BEAT_COLUMN, ONSET_COLUMN, TEMPOGRAM_COLUMNS
from ude_core.errors import UDEError
from ude_core.inference.job import Options, Segment, parse_job_text
from ude_core.motion.motion import KIND_AUDIO, KIND_TEXT, Motion
from ude_core.motion.beats import motion_bas, motion_beat_times, natural_tempo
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
    assert steps.max() <= 1.5 + 1e-9 and steps.min() >= 1 / 1.5 - 1e-9
    src, dst = beatsync.snap(motion, music, 10.0, max_stretch=1.25)
    steps = np.diff(dst) / np.diff(src)
    assert steps.max() <= 1.25 + 1e-9 and steps.min() >= 1 / 1.25 - 1e-9


def test_snap_leaves_beats_it_cannot_reach():
    src, dst = beatsync.snap([5.0], [2.0, 8.0], 10.0)  # the nearest beat is 3 s away: too far a stretch
    assert src.tolist() == [0.0, 10.0] and dst.tolist() == [0.0, 10.0]
    src, dst = beatsync.snap([], [2.0, 8.0], 10.0)
    assert src.tolist() == [0.0, 10.0] and dst.tolist() == [0.0, 10.0]


def test_snap_follows_a_motion_that_drifts_off_the_music_and_back():
    """The motion runs 20 % slow for 6 s, then catches up, a beat and a half late at most.
    Its beats still land on music beats, in order; an extra twitch just after one beat
    may take one beat's place, no more."""
    music = grid(100, 30.0, offset=0.3)
    slow = np.interp(music, [0.0, 6.0, 12.0, 30.0], [0.0, 7.2, 12.0, 30.0])
    twitch = slow[5] + 0.2
    src, dst = beatsync.snap(np.sort(np.append(slow, twitch)), music, 30.0)
    inner = slow[(slow > 0.15) & (slow < 29.85)]
    assert np.isin(src[1:-1], np.append(inner, twitch)).sum() >= len(inner) - 3
    assert np.all(np.isin(dst[1:-1], music)) and np.all(np.diff(dst) > 0)
    steps = np.diff(dst) / np.diff(src)
    assert steps.max() <= 1.5 + 1e-9 and steps.min() >= 1 / 1.5 - 1e-9
    late = src[1:-1] - dst[1:-1]
    assert np.abs(late).max() < 0.6  # within a beat: never the drift of two beats


def test_snap_keeps_aligning_after_a_stretch_with_no_beats():
    """A still pose (no kinematic beat for 8 s) in a long song: the beats after it are
    still moved, not left to the plain playback."""
    music = grid(120, 120.0, offset=0.25)
    motion = music + 0.12
    motion = motion[(motion < 40.0) | (motion > 48.0)]
    src, dst = beatsync.snap(motion, music, 120.0)
    assert (src > 100.0).sum() >= 35
    np.testing.assert_allclose(src[1:-1] - dst[1:-1], 0.12, atol=1e-9)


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


def gliding(seconds, fps=20.0):
    """A body gliding at a constant 1 m/s: no kinematic beat of its own."""
    t = np.arange(int(round(seconds * fps))) / fps
    trans = np.stack([t, np.full_like(t, 0.9), np.zeros_like(t)], axis=1).astype(np.float32)
    return Motion(fps, trans, np.zeros((len(t), 24, 3), np.float32))


def test_accent_puts_the_beats_where_asked_and_keeps_the_ends():
    motion = gliding(8.0)
    beats = grid(120, 8.0, offset=0.3)
    out = beatsync.accent(motion, beats, 0.25)
    assert out.num_frames == motion.num_frames
    np.testing.assert_allclose(out.trans[[0, -1]], motion.trans[[0, -1]], atol=1e-6)
    speed = np.diff(out.trans[:, 0]) * 20.0
    np.testing.assert_allclose(speed[[0, -1]], 1.0, atol=0.02)  # the ends keep their speed: chains meet
    assert np.all(np.diff(out.trans[:, 0]) > 0)  # re-timed, never reversed
    found = motion_beat_times(out)
    inner = beats[(beats > 0.5) & (beats < 7.5)]  # the accent fades out over the first and last beat
    assert len(found) >= len(inner) and np.abs(found[:, None] - inner[None, :]).min(axis=0).max() < 0.03
    assert natural_tempo(found) == pytest.approx(120.0, rel=0.03)
    assert speed.min() < 0.9 and speed.max() > 1.05  # slower into each beat, faster between
    assert beatsync.accent(motion, beats, 0.0) is motion


def test_accent_beats_follow_the_plans_ratio():
    b = grid(180, 6.0, offset=0.1)
    slow = beatsync.SyncPlan(beats=b, music_bpm=180.0, ratio=2.0, scale=0.9)
    np.testing.assert_array_equal(beatsync.accent_beats(slow, b[1::2] + 0.01), b[1::2])  # the motion's phase
    np.testing.assert_array_equal(beatsync.accent_beats(slow, b[0::2] - 0.02), b[0::2])
    half = beatsync.SyncPlan(beats=b, music_bpm=50.0, ratio=0.5, scale=1.0)
    np.testing.assert_allclose(np.diff(beatsync.accent_beats(half, [])), np.diff(b).mean() / 2)
    same = beatsync.SyncPlan(beats=b, music_bpm=120.0, ratio=1.0, scale=1.0)
    np.testing.assert_array_equal(beatsync.accent_beats(same, []), b)


def test_sync_span_accent_gives_a_steady_pace_to_motion_without_one():
    music = grid(120, 12.0, offset=0.2)
    sync = beatsync.plan(music, model_bpm=100.0)
    model = gliding(12.0 * 1.2)
    plain = beatsync.sync_span(model, 240, sync, accent_depth=0.0)
    out = beatsync.sync_span(model, 240, sync, accent_depth=0.25)
    assert natural_tempo(motion_beat_times(plain)) != pytest.approx(120.0, rel=0.2)  # only rounding noise
    assert natural_tempo(motion_beat_times(out)) == pytest.approx(120.0, rel=0.05)
    assert motion_bas(out, music) > 0.8


def test_pipeline_beat_sync_keeps_the_musics_length(pipe, song):
    segs = [Segment("text", prompt="a person waves", seconds=1.0), Segment("audio", path=str(song))]
    (plain,) = pipe.generate(segs, Options(seed=3, beat_sync=False, beat_joins=False))
    (synced,) = pipe.generate(segs, Options(seed=3, beat_joins=False))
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
    (job,) = parse_job_text('beat_accent = 0.4\n[[segments]]\nkind = "text"\nprompt = "x"\nseconds = 1\n',
                            tmp_path)
    assert job.options.beat_accent == 0.4 and Options().beat_accent == 0.3
    for bad in ("0.9", "-0.1", "nan"):
        with pytest.raises(UDEError, match="beat_accent must be between 0 and 0.6"):
            parse_job_text(f'beat_accent = {bad}\n[[segments]]\nkind = "text"\nprompt = "x"\nseconds = 1\n',
                           tmp_path)


def test_cli_switch():
    import argparse

    from ude_core.cli import add_generate_arguments, options_from_args

    parser = argparse.ArgumentParser()
    add_generate_arguments(parser)
    assert options_from_args(parser.parse_args(["--audio", "x.wav"])).beat_sync is True
    assert options_from_args(parser.parse_args(["--audio", "x.wav", "--no-beat-sync"])).beat_sync is False
    assert options_from_args(parser.parse_args(["--audio", "x.wav"]), Options(beat_sync=False)).beat_sync is False
    assert options_from_args(parser.parse_args(["--audio", "x.wav", "--beat-accent", "0.1"])).beat_accent == 0.1
    with pytest.raises(UDEError, match="beat_accent"):
        options_from_args(parser.parse_args(["--audio", "x.wav", "--beat-accent", "2"]))


def test_snap_takes_repeated_beats_once():
    music = grid(120, 10.0, offset=0.25)
    motion = np.repeat(music + 0.1, 2)
    with np.errstate(all="raise"):  # no division by a zero-length step
        src, dst = beatsync.snap(motion, np.repeat(music, 2), 10.0)
    assert np.all(np.diff(src) > 0) and np.all(np.diff(dst) > 0)
    np.testing.assert_allclose(src[1:-1] - dst[1:-1], 0.1)
