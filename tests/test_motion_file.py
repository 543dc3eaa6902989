"""load_motion_file: an .npz of ours or any humanoid .bvh as an SMPL-24 Motion."""

import numpy as np
import pytest

from ude_core.errors import UDEError
from ude_core.io.bvh import BVH, write_bvh
from ude_core.io.motion_file import load_motion_file
from ude_core.motion import rotations as rot
from ude_core.motion.motion import Motion
from ude_core.motion.skeleton import JOINT_NAMES, Skeleton
from test_retarget import Z_UP, smpl_walk

MIXAMO = {"Pelvis": "Hips", "L_Hip": "LeftUpLeg", "R_Hip": "RightUpLeg", "Spine1": "Spine",
          "L_Knee": "LeftLeg", "R_Knee": "RightLeg", "Spine2": "Spine1", "L_Ankle": "LeftFoot",
          "R_Ankle": "RightFoot", "Spine3": "Spine2", "L_Foot": "LeftToeBase", "R_Foot": "RightToeBase",
          "Neck": "Neck", "L_Collar": "LeftShoulder", "R_Collar": "RightShoulder", "Head": "Head",
          "L_Shoulder": "LeftArm", "R_Shoulder": "RightArm", "L_Elbow": "LeftForeArm",
          "R_Elbow": "RightForeArm", "L_Wrist": "LeftHand", "R_Wrist": "RightHand",
          "L_Hand": "LeftHandIndex1", "R_Hand": "RightHandIndex1"}


def blender_export(motion: Motion, unit: float = 100.0) -> BVH:
    """The motion as Blender's BVH exporter writes a Mixamo rig: Z up, "mixamorig:" names,
    six channels (position and XYZ rotation) on every bone, centimetres."""
    sk = Skeleton()
    local = rot.axis_angle_to_matrix(motion.poses.astype(np.float64))
    local = Z_UP @ local @ Z_UP.T  # the same rotations about Blender's axes
    euler = rot.matrix_to_euler(local, "XYZ")
    offsets = sk.offsets @ Z_UP.T * unit
    cols = []
    for j in range(24):
        position = Z_UP @ motion.trans.T if j == 0 else np.repeat(offsets[j][:, None], motion.num_frames, 1)
        cols += [position.T * (unit if j == 0 else 1.0), euler[:, j]]
    channels = [("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")] * 24
    ends = [(j, Z_UP @ np.array([0.0, 0.1, 0.0]) * unit) for j in range(24) if j not in sk.parents]
    return BVH([f"mixamorig:{MIXAMO[n]}" for n in JOINT_NAMES], list(sk.parents), offsets, channels,
               1.0 / motion.fps, np.concatenate(cols, 1), ends)


def test_a_blender_exported_mixamo_bvh(tmp_path):
    motion = smpl_walk(45, noise=0.0)
    path = tmp_path / "exported.bvh"
    write_bvh(path, blender_export(motion))
    assert "ROOT mixamorig:Hips" in path.read_text() and "CHANNELS 6" in path.read_text()
    got = load_motion_file(path)
    assert got.fps == 30.0 and got.num_frames == motion.num_frames
    np.testing.assert_allclose(got.joints(), motion.joints(), atol=2e-3)
    source = got.provenance["source"]
    assert source["format"] == "bvh" and source["file"] == "exported.bvh" and source["frames"] == 45
    # at the engine's rate: the same 1.5 s in 20 fps frames
    at20 = load_motion_file(path, fps=20.0)
    assert at20.fps == 20.0 and at20.num_frames == 30
    np.testing.assert_allclose(at20.joints()[-1], got.joints()[-1], atol=0.05)


def test_an_npz_keeps_its_provenance_and_says_where_it_came_from(tmp_path):
    motion = smpl_walk(20, fps=20.0, noise=0.0)
    motion.provenance = {"format": "ude-provenance", "segments": [{"kind": "text", "prompt": "walk"}]}
    motion.save(tmp_path / "walk.npz")
    got = load_motion_file(tmp_path / "walk.npz")
    np.testing.assert_array_equal(got.poses, motion.poses)
    assert got.provenance["segments"] == motion.provenance["segments"]
    assert got.provenance["source"]["path"] == str((tmp_path / "walk.npz").resolve())


@pytest.mark.parametrize("name, content, message", [
    ("walk.fbx", b"x", "unknown motion format '.fbx'"),
    ("walk", b"x", "unknown motion format"),
    ("gone.bvh", None, "no such file"),
    ("bad.bvh", b"HIERARCHY\nROOT Hips\n{\nOFFSET 0 0\n", "bad.bvh"),
    ("bad.npz", b"not a zip", "not a readable .npz"),
    ("cube.bvh", b"HIERARCHY\nROOT Cube\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\n"
                 b"End Site\n{\nOFFSET 0 1 0\n}\n}\nMOTION\nFrames: 1\nFrame Time: 0.04\n0 0 0\n", "cube.bvh"),
])
def test_bad_files_are_one_line_errors(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(UDEError, match=message) as e:
        load_motion_file(path)
    assert "\n" not in str(e.value)
