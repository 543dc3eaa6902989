"""Music synthesis, beats, the Beat Align Score and beat-aligned time warping."""

import numpy as np
import pytest

from ude_core.motion import beats as B
from ude_core.post import time_warp as W
from ude_research.data import music_pairs as P
from ude_research.data import music_synth as M
from ude_core.errors import UDEError
from ude_core.motion.motion import Motion


@pytest.mark.parametrize("genre", sorted(M.GENRES))
def test_beats_match_rendered_onsets(genre):
    import librosa

    m = M.synthesize(8.0, bpm=110, genre=genre, seed=3, offset=0.25)
    assert m.samples.dtype == np.float32 and len(m.samples) == 8 * M.SAMPLE_RATE
    assert np.abs(m.samples).max() <= 1.0
    env = librosa.onset.onset_strength(y=m.samples, sr=M.SAMPLE_RATE, hop_length=256)
    fps = M.SAMPLE_RATE / 256
    peaks = librosa.util.peak_pick(env, pre_max=3, post_max=3, pre_avg=5, post_avg=5, delta=0.2 * env.max(), wait=3)
    onset_times = peaks / fps
    beats = m.beats[(m.beats > 0.1) & (m.beats < 7.9)]
    near = np.array([np.min(np.abs(onset_times - b)) for b in beats])
    assert np.mean(near < 0.03) >= 0.9, (genre, near)
    # The onset strength is higher right at the beats than in between.
    at = np.array([env[int(round(b * fps)) - 2:int(round(b * fps)) + 3].max() for b in beats])
    between = np.array([env[int(round((b + 30 / 110) * fps)) - 1:int(round((b + 30 / 110) * fps)) + 2].max()
                        for b in beats if b + 0.3 < 7.9])
    assert at.mean() > between.mean()


def test_beat_grid_tempo_and_downbeats():
    for seed in range(12):
        m = M.synthesize(4.0, seed=seed)
        assert 70 <= m.bpm <= 180
        assert np.allclose(np.diff(m.beats), 60 / m.bpm)
        assert set(np.round(m.downbeats, 6)) <= set(np.round(m.beats, 6))
    w = M.synthesize(6.0, bpm=90, genre="waltz", seed=0, offset=0.5)
    assert w.meter == 3 and np.allclose(np.diff(w.downbeats), 3 * 60 / 90)
    assert np.isclose(w.beats[0], 0.5 - 60 / 90 * 0) or w.beats[0] < 0.5  # beats before the offset too
    for bad in (60, 200):
        with pytest.raises(UDEError, match="outside"):
            M.synthesize(2.0, bpm=bad)
    with pytest.raises(UDEError, match="unknown genre"):
        M.synthesize(2.0, genre="polka")


def test_seed_reproducibility():
    a = M.synthesize(3.0, seed=7)
    b = M.synthesize(3.0, seed=7)
    c = M.synthesize(3.0, seed=8)
    assert np.array_equal(a.samples, b.samples) and a.bpm == b.bpm and a.genre == b.genre
    assert not np.array_equal(a.samples[:len(c.samples)], c.samples)


def _bouncer(seconds=10.0, seed=0):
    """A 20 fps motion that squats at irregular times (its kinematic beats)."""
    rng = np.random.default_rng(seed)
    intervals = rng.uniform(0.45, 0.8, 40)
    dips = np.cumsum(intervals)
    dips = dips[dips < seconds - 0.3]
    t = np.arange(int(seconds * 20)) / 20.0
    # Knee bend: a smooth bump between consecutive dips; speed is zero at each dip.
    phase = np.interp(t, np.concatenate([[0], dips, [seconds]]), np.arange(len(dips) + 2))
    bend = 0.6 * np.sin(np.pi * phase) ** 2
    poses = np.zeros((len(t), 24, 3))
    poses[:, 1, 0] = poses[:, 2, 0] = -bend
    poses[:, 4, 0] = poses[:, 5, 0] = 2 * bend
    poses[:, 16, 2], poses[:, 17, 2] = -1.0 - bend, 1.0 + bend
    trans = np.stack([np.zeros_like(t), 0.93 - 0.15 * bend, np.zeros_like(t)], 1)
    return Motion(20.0, trans, poses)


def test_time_warp_identity_and_stretch():
    m = _bouncer(4.0)
    d = (m.num_frames - 1) / 20
    same = W.time_warp(m, [0, 1.0, d], [0, 1.0, d])
    assert same.num_frames == m.num_frames and np.allclose(same.poses, m.poses, atol=1e-5)
    slow = W.time_warp(m, [0, d], [0, 2 * d], smooth=False)
    assert slow.num_frames == 2 * (m.num_frames - 1) + 1
    assert np.allclose(slow.trans[::2], m.trans, atol=1e-5)
    with pytest.raises(ValueError, match="increase"):
        W.time_warp(m, [0, 1, 0.5], [0, 1, 2])
    fine = np.linspace(0, d, 200)
    anchors_s, anchors_d = [0, 1.0, 2.0, d], [0, 1.3, 2.1, d + 0.4]
    mapped = W.warp_map(anchors_s, anchors_d, np.array(anchors_s))
    assert np.allclose(mapped, anchors_d)  # the smooth warp still passes through every anchor
    assert np.all(np.diff(W.warp_map(anchors_s, anchors_d, fine)) > 0)


def test_beat_warp_moves_motion_beats_onto_music_beats():
    m = _bouncer(12.0, seed=1)
    bpm = 100.0
    before = B.motion_bas(m, M.beat_grid(m.seconds, bpm, 0.0)[0])
    w = P.beat_warp(m, bpm)
    grid = M.beat_grid(w.motion.seconds, bpm, w.offset)[0]
    after = B.motion_bas(w.motion, grid)
    # The anchors land exactly on beats; the re-detected beats follow them.
    assert len(w.dst_anchors) >= 8
    assert np.allclose((w.dst_anchors - w.offset) / (60 / bpm), np.round((w.dst_anchors - w.offset) / (60 / bpm)),
                       atol=1e-6)
    assert after > before + 0.25 and after > 0.6, (before, after)


def test_pair_with_music_features_and_evidence():
    m = _bouncer(6.0, seed=2)
    p = P.pair_with_music(m, seed=5, genre="backbeat_rock")
    assert p.audio.shape == (3 * p.motion.num_frames, 438) and p.motion.fps == 20.0
    assert 70 <= p.music.bpm <= 180 and abs(p.music.seconds - p.motion.num_frames / 20) < 1e-6
    assert p.bas_after >= p.bas_uniform - 1e-9 and p.bas_after > p.bas_before
    assert p.info["warp"] in ("beats", "tempo")
    q = P.pair_with_music(m, seed=5, genre="backbeat_rock")
    assert np.array_equal(p.audio, q.audio)  # reproducible from the seed
    still = Motion(20.0, np.zeros((40, 3)), np.zeros((40, 24, 3)))
    with pytest.raises(UDEError, match="kinematic beats"):
        P.pair_with_music(still, seed=0)


def test_choose_tempo_stays_near_natural():
    rng = np.random.default_rng(0)
    for nat in (60, 100, 150, 200):
        for _ in range(20):
            bpm, ratio = P.choose_tempo(nat, rng)
            assert 70 <= bpm <= 180 and ratio in (0.5, 1.0, 2.0)
            assert 0.88 - 1e-9 <= bpm / (nat * ratio) <= 1.12 + 1e-9 or bpm in (70, 180)


def test_a_wide_spread_puts_the_same_motion_at_many_tempos():
    rng = np.random.default_rng(1)
    factors = [bpm / (100 * ratio) for bpm, ratio in (P.choose_tempo(100, rng, jitter=0.3) for _ in range(200))]
    assert 0.7 - 1e-9 <= min(factors) < 0.8 and 1.2 < max(factors) <= 1.3 + 1e-9


def test_hold_legs_keeps_the_upper_body_on_planted_feet():
    from ude_core.motion import rotations as rot

    rng = np.random.default_rng(3)
    m = _bouncer(4.0, seed=4)
    t = np.arange(m.num_frames) / 20.0
    poses = m.poses.copy()
    poses[:, 0] = np.stack([0.3 * np.sin(2 * t), 1.5 * t, 0.1 * np.cos(3 * t)], 1)  # tilts and turns around
    poses[:, 3, 2] = 0.4 * np.sin(5 * t)
    poses[:, 18:20] = rng.normal(0, 0.3, (len(t), 2, 3)).cumsum(0) * 0.1
    m = Motion(20.0, m.trans + np.stack([0.5 * t, 0 * t, 0.2 * t], 1), poses)
    h = P.hold_legs(m)
    j, k = m.joints(), h.joints()
    assert h.num_frames == m.num_frames and h.fps == 20.0
    # The feet and the pelvis never move and the lowest foot is on the floor.
    assert np.abs(k[:, [0, 7, 8, 10, 11]] - k[:1, [0, 7, 8, 10, 11]]).max() < 1e-5
    assert abs(k[:, [7, 8, 10, 11], 1].min()) < 1e-5
    # The torso keeps its tilt and twist off the heading: the spine's global rotation, with the
    # heading taken out, is the original's.
    from ude_core.motion.features import heading_yaw

    def off_heading(motion):
        root = rot.axis_angle_to_matrix(motion.poses[:, 0].astype(np.float64))
        yaw = heading_yaw(root)
        heading = rot.axis_angle_to_matrix(np.stack([0 * yaw, yaw, 0 * yaw], 1))
        return np.swapaxes(heading, -1, -2) @ root @ rot.axis_angle_to_matrix(motion.poses[:, 3].astype(np.float64))

    first = off_heading(h)[:1] @ np.swapaxes(off_heading(m)[:1], -1, -2)  # the held clip's one constant turn
    assert np.allclose(off_heading(h), first @ off_heading(m), atol=1e-5)
    # Arms move as before about the chest.
    rel = lambda x: np.diff(x[:, 20] - x[:, 9], axis=0)
    assert np.linalg.norm(rel(k), axis=-1).mean() > 0.5 * np.linalg.norm(rel(j), axis=-1).mean() > 0
