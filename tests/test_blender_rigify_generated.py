"""A generated Rigify rig, animated through its FK controls.

Its controls follow each other through constraints, not parenting (the spine's FK chain
even runs downwards from the hips), so the add-on measures who follows whom on the rig
itself. The test measures the DEF (deforming) bones, which is what the mesh sees.
Generating the rig takes Rigify several seconds, so it has its own file.
"""

from __future__ import annotations

import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

import ude_blender  # noqa: E402
from ude_blender import apply as ap
from ude_blender import keys, ops
from ude_blender.pure import mapping as mp, timeline


@pytest.fixture(scope="module")
def rig():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ude_blender.register()
    bpy.ops.preferences.addon_enable(module="rigify")
    bpy.ops.object.armature_human_metarig_add()
    bpy.ops.pose.rigify_generate()
    yield bpy.data.objects["rig"]
    ude_blender.unregister()


def test_generated_rigify_follows_smpl_through_its_fk_controls(rig, monkeypatch):
    fake = tb.use_fake_pipeline(monkeypatch)
    scene = bpy.context.scene
    scene.render.fps = 24
    item = scene.ude.segments.add()
    item.kind, item.prompt, item.seconds = "TEXT", "a person dances", 2.0
    scene.ude.target = rig
    m = ops.target_mapping(rig)
    assert m.preset == "rigify" and m.root == "torso" and m.bones["L_Elbow"] == "forearm_fk.L"
    p = ap.prepare(rig, m)
    follows = {p.rig.names[b]: (p.rig.names[p.parents[b]] if p.parents[b] >= 0 else None) for b in p.bones.values()}
    assert follows["forearm_fk.L"] == "upper_arm_fk.L" and follows["thigh_fk.L"] == "spine_fk"
    assert follows["spine_fk"] == "spine_fk.001"  # the lower spine hangs from the hips downwards
    assert bpy.ops.ude.generate() == {"FINISHED"}
    action = rig.animation_data.action
    paths = {f.data_path for f in keys.action_fcurves(action)}
    assert 'pose.bones["upper_arm_parent.L"]["IK_FK"]' in paths  # switched to FK in this action only
    assert 'pose.bones["torso"].location' in paths
    motion = fake.generate(*fake.calls[-1])[0]
    place = timeline.place_chain(motion.segments, 20, motion.num_frames, 24, [None], scene.frame_start)
    deform = mp.resolve(next(x for x in mp.load_presets(mp.bundled_dir()) if x.key == "rigify_deform"),
                        rig.data.bones.keys())
    err = tb.limb_errors(rig, deform.bones, motion, place.frames()[::6], place.times(24)[::6])
    print(f"\ngenerated Rigify (DEF bones): {len(err)} limb directions, max {err.max():.4f} deg")
    assert err.max() < 2.0


def test_a_30_second_result_reaches_rigify_without_freezing_blender(rig, monkeypatch):
    """Generate in its worker thread, the timer applying the result, measured on this main
    thread: each progress tick under 50 ms, applying 30 s (720 frames at 24 fps) onto the
    generated Rigify rig under 1 s, and pressing Generate itself short."""
    import time

    tb.use_fake_pipeline(monkeypatch, delay=1.0)
    scene = bpy.context.scene
    scene.render.fps = 24
    scene.ude.segments.clear()
    item = scene.ude.segments.add()
    item.kind, item.prompt, item.seconds = "TEXT", "a person dances", 30.0
    scene.ude.target, scene.ude.variations, scene.ude.nla = rig, 1, False
    t0 = time.perf_counter()
    assert bpy.ops.ude.generate(threaded=True) == {"FINISHED"}
    pressed = time.perf_counter() - t0
    ticks = tb.run_timer(ops._drain, timeout=60)
    status = bpy.context.window_manager.ude_status
    assert not status.error, status.error
    progress, apply = ticks[:-1], ticks[-1]
    fcs = keys.action_fcurves(rig.animation_data.action)
    frames = max(len(fc.keyframe_points) for fc in fcs)
    print(f"\nRigify, 30 s: pressing Generate {1000 * pressed:.0f} ms; {len(progress)} progress ticks, "
          f"max {1000 * max(progress):.2f} ms; applying {frames} frames x {len(fcs)} curves {1000 * apply:.0f} ms")
    assert frames == 720 + 1 or frames == 720
    assert max(progress) < 0.05 and apply < 1.0
