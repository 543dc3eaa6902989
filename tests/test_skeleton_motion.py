import numpy as np
import pytest

from ude_core.motion import features, rotations as rot
from ude_core.errors import UDEError
from ude_core.motion.motion import Motion, swap_left_right
from ude_core.motion.skeleton import FOOT_JOINTS, JOINT_NAMES, MIRROR, PARENTS, Skeleton, forward_kinematics


def random_motion(t=30, fps=30.0, seed=0):
    rng = np.random.default_rng(seed)
    poses = rng.normal(scale=0.3, size=(t, 24, 3))
    trans = np.cumsum(rng.normal(scale=0.02, size=(t, 3)), 0) + [0, 0.9, 0]
    return Motion(fps, trans, poses)


def test_tree_is_smpl():
    assert len(JOINT_NAMES) == len(PARENTS) == 24
    assert all(p < j for j, p in enumerate(PARENTS))
    assert [JOINT_NAMES[m] for m in MIRROR][:3] == ["Pelvis", "R_Hip", "L_Hip"]


def test_rest_pose_feet_on_floor_left_at_plus_x():
    rest = Skeleton().rest_positions() + Skeleton().offsets[0]
    assert abs(rest[list(FOOT_JOINTS), 1].min()) < 1e-9
    assert rest[JOINT_NAMES.index("L_Shoulder"), 0] > 0 > rest[JOINT_NAMES.index("R_Shoulder"), 0]
    assert rest[15, 1] > 1.3  # head well above the floor


def test_fk_hand_worked_elbow_bend():
    sk = Skeleton()
    local = np.broadcast_to(np.eye(3), (24, 3, 3)).copy()
    local[16] = rot.axis_angle_to_matrix(np.array([0, 0, -np.pi / 2]))  # L_Shoulder arm down
    pos, world = forward_kinematics(local, np.zeros(3), sk.offsets)
    upper = sk.offsets[18]
    # rotating about -Z by 90 degrees sends +X to -Y
    np.testing.assert_allclose(pos[18] - pos[16], [upper[1], -upper[0], upper[2]], atol=1e-9)
    np.testing.assert_allclose(world[20], local[16], atol=1e-12)


def test_fk_torch_matches_numpy():
    import torch

    m = random_motion()
    mats = rot.axis_angle_to_matrix(m.poses.astype(np.float64))
    a, _ = forward_kinematics(mats, m.trans.astype(np.float64), Skeleton().offsets)
    b, _ = forward_kinematics(torch.tensor(mats), torch.tensor(m.trans, dtype=torch.float64), Skeleton().offsets)
    np.testing.assert_allclose(a, b.numpy(), atol=1e-9)


def test_npz_round_trip_with_keys(tmp_path):
    m = random_motion()
    m.tokens = np.arange(7)
    m.segments = np.array([[0, 16, 0], [16, 30, 1]])
    m.texts = ["a person waves"]
    m.save(tmp_path / "m.npz")
    with np.load(tmp_path / "m.npz") as z:
        assert set(z.files) == {"fps", "trans", "poses", "joints", "tokens", "segments", "texts"}
        np.testing.assert_allclose(z["joints"], m.joints(), atol=1e-6)
    back = Motion.load(tmp_path / "m.npz")
    np.testing.assert_allclose(back.poses, m.poses)
    assert back.texts == m.texts and back.fps == m.fps
    np.testing.assert_array_equal(back.segments, m.segments)


def test_load_rejects_bad_files(tmp_path):
    with pytest.raises(UDEError, match="no such file"):
        Motion.load(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(UDEError, match="junk.npz"):
        Motion.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "nan.npz", fps=20.0, trans=np.full((2, 3), np.nan), poses=np.zeros((2, 24, 3)))
    with pytest.raises(UDEError, match="NaN"):
        Motion.load(tmp_path / "nan.npz")


def test_failed_save_keeps_existing_file(tmp_path, monkeypatch):
    path = tmp_path / "m.npz"
    path.write_bytes(b"precious")

    def disk_full(f, **kw):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", disk_full)
    with pytest.raises(OSError):
        random_motion().save(path)
    assert path.read_bytes() == b"precious"
    assert list(tmp_path.iterdir()) == [path]


def test_frames_layout_round_trip():
    m = random_motion()
    f = m.to_frames()
    assert f.shape == (30, 75)
    np.testing.assert_allclose(Motion.from_frames(f, 30).poses, m.poses)
    with pytest.raises(ValueError, match="UDE frames"):
        Motion.from_frames(np.zeros((3, 74)))


def test_resample_keeps_duration_and_endpoints():
    m = random_motion(t=31, fps=30)
    r = m.resample(20)
    assert r.num_frames == 21 and r.fps == 20
    np.testing.assert_allclose(r.joints()[[0, -1]], m.joints()[[0, -1]], atol=1e-5)
    # 10 s at 20 fps is 10 s at 60 fps: 600 frames, and a segment ending at the end still does
    ten = random_motion(t=200, fps=20)
    ten.segments = np.array([[0, 80, 0], [80, 200, 1]])
    up = ten.resample(60)
    assert up.num_frames == 600 and up.segments.tolist() == [[0, 240, 0], [240, 600, 1]]
    np.testing.assert_allclose(up.joints()[::3][:-1], ten.joints()[:-1], atol=1e-5)
    np.testing.assert_allclose(up.joints()[-3:], np.repeat(ten.joints()[-1:], 3, 0), atol=1e-5)  # end holds
    # a frame between two source frames lies between their rotations (slerp, not lerp of axis-angle)
    mid = m.resample(60)
    q0, q1, qm = (rot.axis_angle_to_quat(x.astype(np.float64)) for x in (m.poses[3], m.poses[4], mid.poses[7]))
    np.testing.assert_allclose(rot.quat_slerp(q0, q1, 0.5) * np.sign((rot.quat_slerp(q0, q1, 0.5) * qm).sum(-1))[:, None], qm, atol=1e-5)


def test_canonicalize_faces_plus_z_on_floor():
    m = random_motion()
    turned = m.poses.copy()
    turned[:, 0] = rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(np.array([0, 2.0, 0])) @ rot.axis_angle_to_matrix(m.poses[:, 0].astype(np.float64)))
    c = Motion(m.fps, m.trans + [3, 1, -2], turned).canonicalize()
    j = c.joints()
    across = j[0, 1] - j[0, 2] + j[0, 16] - j[0, 17]
    assert abs(across[2]) < 1e-5 and across[0] > 0
    assert abs(j[:, FOOT_JOINTS, 1].min()) < 1e-5
    np.testing.assert_allclose(c.trans[0, [0, 2]], 0, atol=1e-6)
    # canonicalisation is rigid: distances between joints are unchanged
    j0 = m.joints()
    np.testing.assert_allclose(np.linalg.norm(j[:, 15] - j[:, 7], axis=-1), np.linalg.norm(j0[:, 15] - j0[:, 7], axis=-1), atol=1e-5)


def test_mirror_swaps_sides_and_texts():
    m = random_motion()
    m.texts = ["waves the Left hand, then the right"]
    mm = m.mirror()
    j, jm = m.joints(), mm.joints()
    # the mirror of the left wrist is the right wrist, reflected in x
    np.testing.assert_allclose(jm[:, 21], j[:, 20] * [-1, 1, 1], atol=2e-2)
    np.testing.assert_allclose(mm.mirror().poses, m.poses, atol=1e-6)
    assert mm.texts == ["waves the Right hand, then the left"]
    assert swap_left_right("leftover rights") == "leftover rights"


@pytest.mark.parametrize("layout", ["ude75", "rot6d"])
def test_feature_layouts_round_trip(layout):
    m = random_motion(fps=20).canonicalize()
    f = features.encode(m, layout)
    assert f.shape == (30, features.FRAME_DIMS[layout])
    back = features.decode(f, layout, fps=20)
    offset = back.trans[0] - m.trans[0]
    np.testing.assert_allclose(back.joints() - offset, m.joints(), atol=1e-4)
