import numpy as np
import pytest

from ude_core.motion import features, rotations as rot
from ude_research.data.dataset import Clip, MotionDataset, face_forward, stratum_weights
from ude_core.errors import UDEError
from ude_core.motion.motion import Motion


def turned_walk(yaw, t=40):
    rng = np.random.default_rng(0)
    poses = rng.normal(scale=0.2, size=(t, 24, 3))
    turn = rot.axis_angle_to_matrix(np.array([0.0, yaw, 0.0]))
    poses[:, 0] = rot.matrix_to_axis_angle(turn @ rot.axis_angle_to_matrix(poses[:, 0]))
    path = np.stack([np.sin(np.linspace(0, 3, t)) * 0.3, np.full(t, 0.9), np.linspace(0, 1, t)], 1)
    trans = path @ turn.T + [2.0, 0, -1.0]  # the same walk, turned and moved
    return Motion(20, trans, poses)


@pytest.mark.parametrize("layout", ["rot6d", "ude75"])
def test_face_forward_turns_any_window_to_the_same_start(layout):
    a, b = turned_walk(0.0), turned_walk(2.5)
    fa = features.decode(face_forward(features.encode(a, layout), layout), layout)
    fb = features.decode(face_forward(features.encode(b, layout), layout), layout)
    ja, jb = fa.joints() - fa.trans[:1], fb.joints() - fb.trans[:1]
    np.testing.assert_allclose(ja, jb, atol=1e-4)  # the heading no longer matters
    if layout == "rot6d":  # faces +Z: the pelvis's own forward axis
        forward = rot.axis_angle_to_matrix(fa.poses[0, 0].astype(np.float64))[:, 2]
        assert abs(np.arctan2(forward[0], forward[2])) < 1e-5
    else:  # as Motion.canonicalize: the body's right-to-left line along +X
        j = fa.joints()[0]
        across = j[1] - j[2] + j[16] - j[17]
        assert abs(across[2]) < 1e-4 * np.linalg.norm(across) and across[0] > 0
        np.testing.assert_allclose(fa.trans[0, [0, 2]], 0, atol=1e-5)


def test_sample_crops_whole_tokens_and_normalises(tmp_path):
    m = turned_walk(1.0, t=90)
    f = features.encode(m, "rot6d")
    clips = [Clip("a", "test", "train", ["walk"], 0, 90), Clip("b", "test", "train", ["walk"], 0, 3)]
    ds = MotionDataset.save(tmp_path, clips, f, None)
    batch = ds.sample(ds.clips[:1], 4, 64, np.random.default_rng(0))
    assert batch.motion.shape == (4, 64, 147) and (batch.lengths == 64).all() and batch.texts == ["walk"] * 4
    short = ds.sample(ds.clips[:1], 2, 160, np.random.default_rng(0))
    assert (short.lengths == 88).all() and not short.motion[:, 88:].any()
    with pytest.raises(UDEError, match="shorter than one motion token"):
        ds.sample(ds.clips[1:], 1, 64, np.random.default_rng(0))


def test_stratum_weights_lift_rare_kinds():
    def clip(i, stratum):
        return Clip(f"c{i}", "bandai", "train", ["x"], 0, 8, tags={"stratum": stratum} if stratum else {})

    clips = [clip(i, "run") for i in range(9)] + [clip(9, "walk-back")]
    assert stratum_weights(clips, 0.0) is None  # uniform
    p = stratum_weights(clips, 1.0)
    assert p.sum() == pytest.approx(1.0)
    assert p[9] == pytest.approx(0.5) and p[:9].sum() == pytest.approx(0.5)  # each kind half
    p = stratum_weights(clips, 0.5)
    assert p[9] / p[0] == pytest.approx(3.0)  # 9 ** 0.5
    # clips without a stratum fall back to their source
    mixed = [clip(0, None), clip(1, None), Clip("h", "humanml3d", "train", ["x"], 0, 8)]
    assert stratum_weights(mixed, 1.0)[2] == pytest.approx(0.5)
    with pytest.raises(UDEError, match="balance"):
        stratum_weights(clips, -1.0)


def test_pick_rows_draws_by_weight():
    from ude_research.train.tokens import pick_rows

    class Tok:  # two clips with one cached window each
        def rows(self, clip):
            return np.array([clip])

    rng = np.random.default_rng(0)
    assert set(pick_rows(Tok(), [0, 1], 200, rng, np.array([1.0, 0.0]))) == {0}
    picks = pick_rows(Tok(), [0, 1], 4000, rng, np.array([0.8, 0.2]))
    assert np.mean(np.array(picks) == 1) == pytest.approx(0.2, abs=0.03)


def test_sample_draws_clips_by_weight(tmp_path):
    clips = [Clip(f"c{i}", "bandai", "train", [f"text {i}"], i * 8, 8) for i in range(2)]
    ds = MotionDataset.save(tmp_path, clips, np.zeros((16, 147), np.float32), None)
    b = ds.sample(ds.split("train"), 64, 8, np.random.default_rng(0), p=np.array([0.0, 1.0]))
    assert set(b.texts) == {"text 1"}
