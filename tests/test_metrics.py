"""Metric functions (ude_research.eval.metrics) on hand-made motions with known answers."""

import numpy as np
import pytest

from ude_core.motion.beats import beat_align_score, motion_beats, music_beat_align_score, resample_joints
from ude_research.eval import metrics as M
from ude_core.motion.skeleton import joints_from_poses

FPS = 20


def body(frames=60, trans=None, poses=None):
    """World joints of the SMPL mean body; standing still in the rest pose by default."""
    p = np.zeros((frames, 24, 3)) if poses is None else poses
    t = np.tile([0.0, 0.95, 0.0], (frames, 1)) if trans is None else trans
    return joints_from_poses(p, t)


def bobbing(frames, period, phase=0.0):
    """The whole body moving up and down with a pause every `period` frames (at phase)."""
    t = np.arange(frames)
    trans = np.zeros((frames, 3))
    trans[:, 1] = 0.95 + 0.1 * np.cos(2 * np.pi * (t - phase) / period)
    return body(frames, trans)


# --- kinetic -------------------------------------------------------------------------------

def test_standing_still_has_zero_kinetic_energy():
    k = M.kinetic_features(body(), FPS)
    assert k.shape == (72,)
    np.testing.assert_allclose(k, 0.0, atol=1e-12)


def test_kinetic_features_of_a_constant_walk():
    trans = np.zeros((50, 3))
    trans[:, 1] = 0.95
    trans[:, 2] = np.arange(50) * 0.05  # 1 m/s forward
    k = M.kinetic_features(body(50, trans), FPS).reshape(24, 3)
    np.testing.assert_allclose(k[:, 0], 1.0, atol=1e-9)  # horizontal: (1 m/s)^2
    np.testing.assert_allclose(k[:, 1:], 0.0, atol=1e-9)  # nothing vertical, no acceleration


def test_kinetic_features_see_vertical_motion_and_acceleration():
    k = M.kinetic_features(bobbing(80, 20), FPS).reshape(24, 3)
    assert (k[:, 1] > 0.01).all() and (k[:, 2] > 0.1).all()
    np.testing.assert_allclose(k[:, 0], 0.0, atol=1e-9)


def test_canonical_joints_undo_heading_and_position():
    poses = np.zeros((10, 24, 3))
    poses[:, 16, 2] = np.linspace(0, 1, 10)  # some arm motion
    a = body(10, poses=poses)
    poses_turned = poses.copy()
    poses_turned[:, 0] = [0.0, 1.1, 0.0]  # turned 63 degrees about +Y
    trans = np.tile([3.0, 0.95, -2.0], (10, 1))
    b = body(10, trans=trans, poses=poses_turned)
    np.testing.assert_allclose(M.canonical_joints(a), M.canonical_joints(b), atol=1e-9)
    np.testing.assert_allclose(M.canonical_joints(b)[0, 0], 0.0, atol=1e-12)


def test_bad_joints_are_refused():
    # joints reach the metrics from our own forward kinematics: a bad array is a bug, not the user's
    with pytest.raises(ValueError, match=r"\(T, 24, 3\)"):
        M.kinetic_features(np.zeros((10, 22, 3)), FPS)
    with pytest.raises(ValueError, match="NaN"):
        M.geometric_features(np.full((10, 24, 3), np.nan), FPS)


# --- geometric -----------------------------------------------------------------------------

def test_geometric_features_shape_and_range():
    rng = np.random.default_rng(0)
    poses = rng.normal(0, 0.4, (90, 24, 3))
    trans = np.cumsum(rng.normal(0, 0.02, (90, 3)), 0) + [0, 0.95, 0]
    g = M.geometric_features(body(90, trans, poses), FPS)
    assert g.shape == (32,) and len(M.GEOMETRIC_NAMES) == 32 == len(set(M.GEOMETRIC_NAMES))
    assert ((g >= 0) & (g <= 1)).all()
    assert 0 < g.sum() < 32  # random poses make some relations true, not all
    rel = M.geometric_relations(body(90, trans, poses), FPS)
    assert rel.shape == (90, 32) and rel.dtype == bool


def names_true(joints):
    return {n for n, v in zip(M.GEOMETRIC_NAMES, M.geometric_features(joints, FPS)) if v > 0.5}


def test_geometric_relations_of_known_poses():
    rest = names_true(body())
    # T-pose: arms out to the sides, hands far apart, nothing moving, nothing bent
    assert {"l_wrist_out_sideways", "r_wrist_out_sideways", "hands_far_apart"} <= rest
    assert not {n for n in rest if "fast" in n or "moving" in n or "bent" in n}
    poses = np.zeros((30, 24, 3))
    poses[:, 18, 1] = -2.0  # left elbow folded about -Y: forearm forward
    poses[:, 5, 0] = 2.0  # right knee bent
    got = names_true(body(30, poses=poses))
    assert {"l_elbow_bent", "r_knee_bent", "l_wrist_in_front"} <= got
    assert not {"r_elbow_bent", "l_knee_bent", "r_wrist_in_front"} & got
    trans = np.zeros((30, 3))
    trans[:, 1] = 0.95
    trans[:, 2] = np.arange(30) * 0.1  # 2 m/s
    assert {"root_fast", "l_wrist_fast", "l_ankle_fast"} <= names_true(body(30, trans))


def test_geometric_features_do_not_depend_on_frame_rate():
    a = M.geometric_features(bobbing(120, 40), FPS)
    fine = resample_joints(bobbing(120, 40), FPS, 60)
    b = M.geometric_features(fine, 60)
    assert np.abs(a - b).max() < 0.1


# --- FID and diversity ---------------------------------------------------------------------

def test_fid_of_a_set_with_itself_is_zero_and_grows_with_a_shift():
    rng = np.random.default_rng(1)
    real = rng.normal(size=(200, 8))
    assert M.fid(real, real) < 1e-6
    shifts = [M.fid(real, real + s) for s in (0.5, 1.0, 2.0)]
    assert shifts[0] > 0.1 and shifts[0] < shifts[1] < shifts[2]
    # normalised by the real std: scaling both sets changes nothing
    assert M.fid(real * 10, real * 10 + 10) == pytest.approx(shifts[1], rel=1e-6)


def test_frechet_distance_matches_the_1d_formula():
    rng = np.random.default_rng(2)
    a, b = rng.normal(1.0, 2.0, (5000, 1)), rng.normal(-1.0, 0.5, (5000, 1))
    s1, s2 = a.std(ddof=1), b.std(ddof=1)
    want = (a.mean() - b.mean()) ** 2 + s1 ** 2 + s2 ** 2 - 2 * s1 * s2
    assert M.frechet_distance(a, b) == pytest.approx(want, rel=1e-6)


def test_fid_survives_fewer_samples_than_dimensions_and_constant_columns():
    rng = np.random.default_rng(3)
    real, gen = rng.normal(size=(10, 72)), rng.normal(size=(12, 72))
    real[:, 5] = 0.0  # a feature the real set never varies in
    value = M.fid(real, gen)
    assert np.isfinite(value) and value > 0


def test_diversity():
    rng = np.random.default_rng(4)
    real = rng.normal(size=(50, 6))
    assert M.diversity(real, np.ones((10, 6))) == 0.0
    x = np.array([[0.0, 0.0], [3.0, 4.0]])
    assert M.mean_pairwise_distance(x) == pytest.approx(5.0)
    assert M.diversity(real, real * 2) == pytest.approx(2 * M.diversity(real, real))


# --- beat alignment ------------------------------------------------------------------------

def test_beat_align_score_definition():
    assert beat_align_score([10, 20, 30], [10, 20, 30]) == 1.0
    assert beat_align_score([10], [13, 40]) == pytest.approx(np.exp(-9 / 18))
    # the mean runs over music beats: extra motion beats cost nothing, missed music beats do
    assert beat_align_score([10, 20], [10, 15, 20, 25]) == 1.0
    assert beat_align_score([10, 15, 20, 25], [10, 20]) == pytest.approx(0.5 + 0.5 * np.exp(-25 / 18))
    assert beat_align_score([10], []) == 0.0
    assert beat_align_score([], [10]) is None


def test_motion_beats_are_the_pauses():
    beats = motion_beats(bobbing(200, 40))
    # the body pauses at the top and at the bottom of each bob: every 20 frames
    inner = beats[(beats > 10) & (beats < 190)]
    np.testing.assert_array_equal(inner, np.arange(20, 190, 20))
    assert len(motion_beats(body(100))) == 0  # no pause in a motion that never moves


def test_bas_is_one_on_the_beat_and_low_off_it():
    joints = bobbing(200, 40)  # 20 fps: a pause every 20 frames = every second
    on = np.arange(60, 600, 60)  # music beats every second, in 60 fps audio frames
    off = on + 30  # half a beat later
    assert music_beat_align_score(joints, FPS, on) > 0.95
    assert music_beat_align_score(joints, FPS, off) < 0.05
    # at 20 fps the same motion and beats also agree
    assert beat_align_score(on / 3, motion_beats(joints)) > 0.95


def test_bas_ignores_music_beats_after_the_motion():
    joints = bobbing(100, 40)
    beats = np.array([60, 120, 2000, 3000])
    assert music_beat_align_score(joints, FPS, beats) > 0.95


def test_resample_joints_keeps_time():
    j = bobbing(21, 10)
    up = resample_joints(j, 20, 60)
    assert len(up) == 61
    np.testing.assert_allclose(up[::3], j, atol=1e-12)


# --- reconstruction errors and retrieval ---------------------------------------------------

def test_ape_of_identical_motion_is_zero_and_a_shift_is_its_length():
    j = bobbing(50, 20)
    e = M.position_errors(j, j, FPS)
    assert set(e) == {"ape", "ape_root", "ave", "ave_root", "avar", "avar_root"}
    assert all(v == 0.0 for v in e.values())
    e = M.position_errors(j, j + [0.3, 0.0, 0.4], FPS)
    assert e["ape"] == pytest.approx(0.5) and e["ape_root"] == pytest.approx(0.5)
    assert e["ave"] == pytest.approx(0.0, abs=1e-12) and e["avar"] == pytest.approx(0.0, abs=1e-12)
    # different lengths: compared over the shared frames
    assert M.position_errors(j, j[:30], FPS)["ape"] == 0.0


def test_ave_is_a_velocity_error_in_metres_per_second():
    still = body(40)
    trans = np.zeros((40, 3))
    trans[:, 1] = 0.95
    trans[:, 0] = np.arange(40) * 0.05  # 1 m/s sideways
    e = M.position_errors(still, body(40, trans), FPS)
    assert e["ave"] == pytest.approx(1.0) and e["ave_root"] == pytest.approx(1.0)


def test_retrieval_accuracy_and_candidates():
    sims = np.array([[0.9, 0.1, 0.2], [0.1, 0.5, 0.0], [0.3, 0.3, 0.3]])
    assert M.retrieval_ranks(sims).tolist() == [0, 1, 2]  # ties count against the true text
    acc = M.retrieval_accuracy(sims, ks=(1, 2))
    assert acc == {1: pytest.approx(1 / 3), 2: pytest.approx(2 / 3)}
    rng = np.random.default_rng(0)
    c = M.retrieval_candidates([0, 1, 2], [{0}, {1, 5}, {2}], 100, 61, rng)
    assert c.shape == (3, 61) and c[:, 0].tolist() == [0, 1, 2]
    assert 5 not in c[1] and all(len(set(row)) == 61 for row in c)
    small = M.retrieval_candidates([0, 1], [{0}, {1}], 4, 61, rng)
    assert small.shape == (2, 4)  # only 4 distinct texts: everything is a candidate


def _feet_moving(speed: float, height: float, fps: float, seconds: float = 2.0) -> np.ndarray:
    """Joints whose ankles and toes slide along +X at `speed` m/s, `height` above the floor."""
    t = np.arange(int(round(seconds * fps))) / fps
    j = np.zeros((len(t), 24, 3))
    j[:, :, 1] = 1.0
    j[:, [7, 8, 10, 11], 1] = height
    j[:, :, 0] = (speed * t)[:, None]
    return j


def test_skating_ratio_is_gmds_measure_at_any_frame_rate():
    from ude_research.eval.metrics import skating_ratio

    for fps in (20.0, 30.0, 60.0):
        skating, near = skating_ratio(_feet_moving(1.0, 0.02, fps), fps)
        assert near == 4 * 39 and skating == near  # 2 s at 20 steps a second, four joints
        assert skating_ratio(_feet_moving(0.4, 0.02, fps), fps)[0] == 0  # 2 cm a step: not skating
        assert skating_ratio(_feet_moving(0.6, 0.02, fps), fps)[0] == 4 * 39  # 3 cm a step: skating
        assert skating_ratio(_feet_moving(3.0, 0.08, fps), fps) == (0, 0)  # off the floor: not counted
    # the floor may be elsewhere than y = 0
    assert skating_ratio(_feet_moving(1.0, 0.52, 20.0), 20.0, floor=0.5)[0] == 4 * 39
