"""Our BVH reader and writer against Blender's own BVH exporter and importer (bpy 5.0)."""

import numpy as np
import pytest

bpy = pytest.importorskip("bpy", reason="bpy (the Blender module) is not installed")

from ude_core.io.bvh import parse_bvh, read_bvh, write_bvh  # noqa: E402
from ude_core.motion.motion import Motion  # noqa: E402
from ude_core.io.bvh_to_smpl import motion_to_bvh  # noqa: E402

MM = 1e-3


def _reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.fixture(autouse=True)
def fresh_blender():
    _reset()
    yield
    _reset()


def _make_rig():
    """An armature with rolled bones, connected and free children, and mixed rotation modes."""
    scene = bpy.context.scene
    arm = bpy.data.armatures.new("Rig")
    ob = bpy.data.objects.new("Rig", arm)
    scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode="EDIT")
    bones = [  # name, head, tail, parent, connected, roll
        ("root", (0, 0, 1), (0, 0.1, 1.2), None, False, 0.3),
        ("spine", (0, 0.1, 1.2), (0, 0, 1.6), "root", True, -0.5),
        ("arm.L", (0.2, 0, 1.5), (0.6, 0.1, 1.45), "spine", False, 1.0),
        ("hand.L", (0.6, 0.1, 1.45), (0.8, 0.1, 1.3), "arm.L", True, 0.2),
        ("leg.R", (-0.1, 0, 1.0), (-0.15, 0.05, 0.5), "root", False, 2.0),
        ("foot.R", (-0.15, 0.05, 0.5), (-0.15, -0.1, 0.45), "leg.R", True, -1.2),
    ]
    for name, head, tail, parent, connect, roll in bones:
        b = arm.edit_bones.new(name)
        b.head, b.tail, b.roll = head, tail, roll
        if parent:
            b.parent = arm.edit_bones[parent]
            b.use_connect = connect
    bpy.ops.object.mode_set(mode="POSE")
    modes = {"root": "QUATERNION", "spine": "ZXY", "arm.L": "XYZ", "hand.L": "YZX", "leg.R": "QUATERNION",
             "foot.R": "ZYX"}
    rng = np.random.default_rng(0)
    for frame in range(1, 5):
        for pb in ob.pose.bones:
            pb.rotation_mode = modes[pb.name]
            if pb.rotation_mode == "QUATERNION":
                q = rng.normal(size=4)
                pb.rotation_quaternion = q / np.linalg.norm(q)
                pb.keyframe_insert("rotation_quaternion", frame=frame)
            else:
                pb.rotation_euler = rng.uniform(-1.5, 1.5, 3)
                pb.keyframe_insert("rotation_euler", frame=frame)
            if not pb.bone.use_connect:
                pb.location = rng.uniform(-0.2, 0.2, 3)
                pb.keyframe_insert("location", frame=frame)
    bpy.ops.object.mode_set(mode="OBJECT")
    return ob


def test_reader_fk_matches_blender_exporter(tmp_path):
    ob = _make_rig()
    scene = bpy.context.scene
    heads = []
    for frame in range(1, 5):
        scene.frame_set(frame)
        heads.append({pb.name: np.array(pb.head) for pb in ob.pose.bones}
                     | {pb.name + " tail": np.array(pb.tail) for pb in ob.pose.bones})
    path = tmp_path / "rig.bvh"
    scale = 100.0  # metres in Blender, centimetres in the file
    assert bpy.ops.export_anim.bvh(filepath=str(path), frame_start=1, frame_end=4,
                                   global_scale=scale) == {"FINISHED"}
    bvh = read_bvh(path)
    assert bvh.num_frames == 4 and set(bvh.names) == set(heads[0]) - {n for n in heads[0] if n.endswith(" tail")}
    assert any(len(c) == 3 for c in bvh.channels) and any(len(c) == 6 for c in bvh.channels[1:])
    pos, _ = bvh.fk()
    ends = bvh.end_site_positions()
    # Blender's exporter writes armature space (Z up) without any axis change.
    errors = []
    for f in range(4):
        for i, name in enumerate(bvh.names):
            errors.append(np.abs(pos[f, i] / scale - heads[f][name]).max())
        for e, (j, _) in enumerate(bvh.end_sites):
            errors.append(np.abs(ends[f, e] / scale - heads[f][bvh.names[j] + " tail"]).max())
    print(f"\nBlender exporter -> our FK: max error {max(errors) * 1000:.2e} mm")
    assert max(errors) < MM, f"max error {max(errors) * 1000:.4f} mm"


def _blender_heads(ob, names, frames):
    """World positions of pose-bone heads per frame, converted from Blender's Z up to Y up."""
    scene = bpy.context.scene
    out = np.zeros((frames, len(names), 3))
    for f in range(frames):
        scene.frame_set(1 + f)  # the importer puts BVH frame 0 on Blender frame 1
        for i, n in enumerate(names):
            x, y, z = ob.matrix_world @ ob.pose.bones[n].head
            out[f, i] = (x, z, -y)  # the importer's default: BVH -Z forward, Y up
    return out


def _import(path):
    assert bpy.ops.import_anim.bvh(filepath=str(path)) == {"FINISHED"}
    ob = bpy.context.object
    assert ob.type == "ARMATURE"
    return ob


def test_blender_importer_matches_our_smpl_bvh(tmp_path):
    rng = np.random.default_rng(1)
    frames = 5
    poses = rng.normal(scale=0.4, size=(frames, 24, 3))
    trans = rng.normal(scale=0.3, size=(frames, 3)) + [0, 0.9, 0]
    path = tmp_path / "clip.bvh"
    write_bvh(path, motion_to_bvh(Motion(20.0, trans, poses)))
    ours = read_bvh(path)
    pos, _ = ours.fk()
    got = _blender_heads(_import(path), ours.names, frames)
    err = np.abs(got - pos).max()
    print(f"\nour SMPL BVH -> Blender importer: max error {err * 1000:.2e} mm")
    assert err < MM, f"max error {err * 1000:.4f} mm"


MIXED = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 95 0
\tCHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
\tJOINT Chest
\t{
\t\tOFFSET 0 20 -2
\t\tCHANNELS 6 Zrotation Xrotation Yrotation Xposition Yposition Zposition
\t\tJOINT Arm
\t\t{
\t\t\tOFFSET 15 5 0
\t\t\tCHANNELS 3 Xrotation Zrotation Yrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 25 0 0
\t\t\t}
\t\t}
\t}
\tJOINT Leg
\t{
\t\tOFFSET -9 -4 1
\t\tCHANNELS 3 Yrotation Zrotation Xrotation
\t\tJOINT Shin
\t\t{
\t\t\tOFFSET 0 -40 0
\t\t\tCHANNELS 3 Zrotation Yrotation Xrotation
\t\t}
\t}
}
MOTION
Frames: 4
Frame Time: 0.0333333
"""


def test_blender_importer_matches_mixed_channel_orders(tmp_path):
    # Every rotation order, position channels after the rotations on a child, centimetres.
    rng = np.random.default_rng(2)
    rows = []
    for _ in range(4):
        row = list(rng.normal(scale=10, size=3)) + list(rng.uniform(-120, 120, 3))
        row += list(rng.uniform(-120, 120, 3)) + list(np.array([0, 20, -2]) + rng.normal(size=3))
        row += list(rng.uniform(-120, 120, 9))
        rows.append(" ".join(f"{v:.6f}" for v in row))
    bvh = parse_bvh(MIXED + "\n".join(rows) + "\n", "mixed.bvh")
    path = tmp_path / "mixed.bvh"
    write_bvh(path, bvh)
    ours = read_bvh(path)
    pos, _ = ours.fk()
    got = _blender_heads(_import(path), ours.names, 4)
    err = np.abs(got - pos).max() * 0.01  # centimetres -> metres
    print(f"\nour mixed-channel BVH -> Blender importer: max error {err * 1000:.2e} mm")
    assert err < MM, f"max error {err * 1000:.4f} mm"
