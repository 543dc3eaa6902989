"""Retargeting in Blender: the rig's world-space limb directions follow SMPL's.

Rigify's human metarig (T-pose-ish, Z up, its own proportions), and a Mixamo-named rig in
an A-pose as an FBX import leaves it (Y up inside the armature, the object turned and
scaled 0.01, random bone rolls), with and without the mixamorig: prefix. The motion goes
through the real operator (auto-detection, planning, key writing) and the angles are
measured on Blender's own evaluated pose.
"""

from __future__ import annotations

import numpy as np
import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

import ude_blender  # noqa: E402
from ude_blender import ops
from ude_blender.pure import timeline

MAX_DEGREES = 2.0  # "within a few degrees"; the maths is exact, so it is far below this


@pytest.fixture(scope="module")
def addon():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ude_blender.register()
    yield
    ude_blender.unregister()


def fresh():
    bpy.ops.wm.read_factory_settings(use_empty=True)  # also disables Rigify again


def generate_onto(obj, fake, fps=24, seconds=2.0, in_place=False):
    scene = bpy.context.scene
    scene.render.fps = fps
    scene.ude.segments.clear()
    item = scene.ude.segments.add()
    item.kind, item.prompt, item.seconds = "TEXT", "a person dances", seconds
    scene.ude.target = obj
    scene.ude.in_place = in_place
    assert bpy.ops.ude.generate() == {"FINISHED"}
    motion = fake.generate(*fake.calls[-1])[0]
    return motion, timeline.place_chain(motion.segments, 20, motion.num_frames, fps, [None], scene.frame_start)


def measure(obj, fake, **kw):
    motion, place = generate_onto(obj, fake, **kw)
    m = ops.target_mapping(obj)
    frames, times = place.frames()[::5], place.times(bpy.context.scene.render.fps)[::5]
    return tb.limb_errors(obj, m.bones, motion, frames, times), m, motion, place


def test_rigify_human_metarig(addon, monkeypatch):
    fresh()
    fake = tb.use_fake_pipeline(monkeypatch)
    bpy.ops.preferences.addon_enable(module="rigify")
    bpy.ops.object.armature_human_metarig_add()
    meta = bpy.context.object
    err, m, _, _ = measure(meta, fake)
    print(f"\nRigify metarig: {len(err)} limb directions, max {err.max():.4f} deg, mean {err.mean():.4f} deg")
    assert m.preset == "rigify_metarig" and len(m.bones) == 22
    assert err.max() < MAX_DEGREES


@pytest.mark.parametrize("prefix", ["mixamorig:", ""])
def test_mixamo_a_pose(addon, monkeypatch, prefix):
    fresh()
    fake = tb.use_fake_pipeline(monkeypatch)
    rig = tb.mixamo_apose(prefix=prefix)
    err, m, motion, place = measure(rig, fake, fps=30)
    print(f"\nMixamo A-pose ({prefix or 'no prefix'}): {len(err)} limb directions, max {err.max():.4f} deg")
    assert m.preset == "mixamo" and m.bones["Pelvis"] == prefix + "Hips"
    assert err.max() < MAX_DEGREES
    # A-pose arms hang 45 degrees down at rest; in SMPL's T-pose frame they are level
    arm = rig.data.bones[prefix + "LeftArm"]
    d = np.array(arm.tail_local - arm.head_local)
    assert 40 < np.degrees(np.arcsin(-d[1] / np.linalg.norm(d))) < 55  # Y is up inside this armature
    # root motion scaled to the rig (1.15x SMPL) and carried through the object's 0.01 scale
    scene = bpy.context.scene
    hips = rig.pose.bones[prefix + "Hips"]
    scene.frame_set(place.first)
    start = np.array(rig.matrix_world @ hips.head)
    scene.frame_set(place.last)
    end = np.array(rig.matrix_world @ hips.head)
    trans, _ = motion.sample_at(place.times(30)[[0, -1]])
    smpl_travel = trans[1, 2] - trans[0, 2]  # forward, SMPL +Z
    assert -(end[1] - start[1]) == pytest.approx(1.15 * smpl_travel, rel=0.02)  # the rig faces -Y


def test_in_place_keeps_the_rig_over_its_spot(addon, monkeypatch):
    fresh()
    fake = tb.use_fake_pipeline(monkeypatch)
    rig = tb.mixamo_apose()
    _, place = generate_onto(rig, fake, in_place=True)
    hips = rig.pose.bones["mixamorig:Hips"]
    spots = []
    for f in (place.first, place.last):
        bpy.context.scene.frame_set(f)
        spots.append(np.array(rig.matrix_world @ hips.head))
    np.testing.assert_allclose(spots[0][:2], spots[1][:2], atol=1e-4)
