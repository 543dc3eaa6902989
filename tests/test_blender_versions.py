"""What differs between the Blenders the add-on supports (4.2 LTS to 5.2, `make
test-blender`): the action layout. 4.2/4.3 have no slotted actions (the legacy path:
action.fcurves with groups); 4.4+ put the curves in a layer's strip, per slot. Keys,
stashing, NLA strips and restore-on-failure are checked on whichever this bpy has."""

from __future__ import annotations

import numpy as np
import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

from ude_blender import keys, ops  # noqa: E402

from test_blender_support import addon, fake  # noqa: E402,F401  (shared fixtures)


def animated_mixamo():
    arm = tb.mixamo_apose()
    bone = arm.pose.bones["mixamorig:LeftArm"]
    bone.rotation_quaternion = (0.9, 0.1, 0.2, 0.3)
    bone.keyframe_insert("rotation_quaternion", frame=5)
    return arm, arm.animation_data.action


def test_the_action_path_is_chosen_by_feature():
    assert keys.SLOTTED == ("slots" in bpy.types.Action.bl_rna.properties)
    assert keys.SLOTTED == (bpy.app.version >= (4, 4, 0))  # what Blender's release notes say
    if bpy.app.version < (5, 0, 0):
        assert "fcurves" in bpy.types.Action.bl_rna.properties  # the legacy API is still there


def test_keys_stash_and_nla_on_this_blenders_actions(fake):
    scene = bpy.context.scene
    arm, before = animated_mixamo()
    scene.ude.target = arm
    for prompt in ("a person waves", "a person jumps"):
        item = scene.ude.segments.add()
        item.kind, item.prompt, item.seconds = "TEXT", prompt, 1.0
    scene.ude.variations, scene.ude.nla = 2, True
    assert bpy.ops.ude.generate() == {"FINISHED"}, bpy.context.window_manager.ude_status.error
    ad = arm.animation_data
    made = [a for a in bpy.data.actions if a.name.startswith("UDE")]
    assert len(made) == 2 and all(a.use_fake_user for a in made)
    first = next(a for a in made if not a.name.endswith("v2"))
    for action in made:
        fcs = keys.action_fcurves(action)
        assert fcs and all(len(fc.keyframe_points) > 1 or fc.data_path.endswith("]") for fc in fcs)
        assert {fc.group.name for fc in fcs if fc.group} >= {"mixamorig:Hips", "mixamorig:LeftArm"}
        co = np.empty(2 * len(fcs[0].keyframe_points), dtype=np.float32)
        fcs[0].keyframe_points.foreach_get("co", co)
        assert co[0] == scene.frame_start and np.all(np.diff(co[0::2]) > 0)
        if keys.SLOTTED:
            assert action.is_action_layered and len(action.slots) == 1
        else:
            assert len(action.fcurves) == len(fcs) and not getattr(action, "is_action_layered", False)
    stashed = [t for t in ad.nla_tracks if t.name == keys.STASH_TRACK]
    assert all(t.mute for t in stashed)
    assert {s.action.name for t in stashed for s in t.strips} >= {before.name, "UDE a person waves v2"}
    (segments,) = [t for t in ad.nla_tracks if t.name == "UDE segments"]
    assert [s.name for s in segments.strips] == ["a person waves", "a person jumps"]
    assert all(s.action == first for s in segments.strips) and ad.action is None
    if keys.SLOTTED:
        assert all(s.action_slot == first.slots[0] for s in segments.strips)
    arm.animation_data.action = first  # plays back: the keyed pose moves between frames
    scene.frame_set(scene.frame_start)
    a = np.array(arm.pose.bones["mixamorig:LeftArm"].matrix)
    scene.frame_set(scene.frame_start + 10)
    assert not np.allclose(a, np.array(arm.pose.bones["mixamorig:LeftArm"].matrix))


@pytest.mark.parametrize("where", ["keys.assign", "keys.segment_strips"])
def test_restore_on_failure_on_this_blenders_actions(fake, monkeypatch, where):
    scene = bpy.context.scene
    arm, before = animated_mixamo()
    scene.ude.target = arm
    item = scene.ude.segments.add()
    item.kind, item.prompt, item.seconds = "TEXT", "a person waves", 1.0
    scene.ude.nla = where == "keys.segment_strips"
    slot = arm.animation_data.action_slot if keys.SLOTTED else None
    name = where.split(".")[1]
    real = getattr(keys, name)

    def fails(*args, **kw):
        real(*args, **kw)  # half done: the new action in place, the old one stashed
        raise RuntimeError("Blender refused")

    monkeypatch.setattr(keys, name, fails)
    request = ops.build_request(bpy.context)
    ops.start(request, ops.make_work(request)).thread.join(5)
    tb.drain()
    assert bpy.context.window_manager.ude_status.error == "internal error (RuntimeError: Blender refused)"
    ad = arm.animation_data
    assert ad.action == before and len(ad.nla_tracks) == 0
    assert [a.name for a in bpy.data.actions] == [before.name]
    if keys.SLOTTED:
        assert ad.action_slot == slot
