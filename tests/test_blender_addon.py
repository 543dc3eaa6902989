"""The add-on in the bpy 5.0 module: registration, Generate (sync and through the worker
queue), Cancel, errors, existing animation, undo, NLA layout, and key-writing speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

import ude_blender  # noqa: E402
from ude_blender import apply as ap
from ude_blender import blender_rig, keys, ops, props
from ude_blender.pure import rig_retarget as retarget, timeline


from test_blender_support import addon, fake  # noqa: E402,F401  (shared fixtures)


def add_text(scene, prompt="a person waves", seconds=3.0):
    item = scene.ude.segments.add()
    item.kind, item.prompt, item.seconds = "TEXT", prompt, seconds
    return item


def status():
    return bpy.context.window_manager.ude_status


drain = tb.drain


def fcurve_frames(action):
    fcs = keys.action_fcurves(action)
    co = np.empty(2 * len(fcs[0].keyframe_points), dtype=np.float32)
    fcs[0].keyframe_points.foreach_get("co", co)
    return fcs, co[0::2]


def test_register_and_unregister_twice(addon):
    for _ in range(2):
        ude_blender.unregister()
        assert not hasattr(bpy.types.Scene, "ude") and not hasattr(bpy.types.Object, "ude_rig")
        assert "generate" not in dir(bpy.ops.ude)
        ude_blender.register()
        assert hasattr(bpy.types.Scene, "ude") and hasattr(bpy.types.WindowManager, "ude_status")
        assert "generate" in dir(bpy.ops.ude) and "install_dependencies" in dir(bpy.ops.ude)
        assert ops._on_load_pre in bpy.app.handlers.load_pre
    assert bpy.app.handlers.load_pre.count(ops._on_load_pre) == 1


def test_generate_on_a_fresh_scene_makes_the_smpl_armature_and_one_action(fake):
    scene = bpy.context.scene
    scene.render.fps = 24
    add_text(scene, seconds=3.0)
    assert bpy.ops.ude.generate() == {"FINISHED"}
    arm = scene.ude.target
    assert arm is not None and arm.type == "ARMATURE" and len(arm.data.bones) == 24
    body = [c for c in arm.children if c.type == "MESH"]
    assert body and body[0].modifiers["Armature"].object == arm and len(body[0].vertex_groups) == 24
    action = arm.animation_data.action
    fcs, frames = fcurve_frames(action)
    assert len(fcs) == 24 * 4 + 3  # a quaternion per joint and the pelvis location
    assert frames[0] == 1 and frames[-1] == 72 and len(frames) == 72  # 3 s at 24 fps
    assert (scene.frame_start, scene.frame_end) == (1, 72)
    assert action.use_fake_user
    # the figure really moves like the motion
    motion = fake.generate(*fake.calls[-1])[0]
    place = timeline.place_chain(motion.segments, 20, motion.num_frames, 24, [None], 1)
    err = tb.limb_errors(arm, {n: n for n in tb.JOINT_NAMES}, motion, place.frames()[::9], place.times(24)[::9])
    assert err.max() < 0.5
    assert arm.ude_rig.preset == "smpl" and len(arm.ude_rig.bones) == 24


def test_existing_animation_is_never_overwritten(fake):
    scene = bpy.context.scene
    arm = tb.mixamo_apose()
    arm.pose.bones["mixamorig:LeftArm"].rotation_quaternion = (0.9, 0.1, 0.2, 0.3)
    arm.pose.bones["mixamorig:LeftArm"].keyframe_insert("rotation_quaternion", frame=5)
    old = arm.animation_data.action
    old_name, old_keys = old.name, [tuple(k.co) for f in keys.action_fcurves(old) for k in f.keyframe_points]
    scene.ude.target = arm
    add_text(scene, seconds=1.0)
    bpy.ops.ude.generate()
    first = arm.animation_data.action
    bpy.ops.ude.generate()
    second = arm.animation_data.action
    assert len({old.name, first.name, second.name}) == 3
    assert bpy.data.actions.get(old_name) is old and old.use_fake_user
    assert [tuple(k.co) for f in keys.action_fcurves(old) for k in f.keyframe_points] == old_keys
    stashed = [s.action for t in arm.animation_data.nla_tracks for s in t.strips if t.name == keys.STASH_TRACK]
    assert old in stashed and first in stashed
    assert all(t.mute for t in arm.animation_data.nla_tracks if t.name == keys.STASH_TRACK)


def test_variations_make_one_action_each(fake):
    scene = bpy.context.scene
    add_text(scene, seconds=1.0)
    scene.ude.variations = 3
    bpy.ops.ude.generate()
    arm = scene.ude.target
    names = sorted(a.name for a in bpy.data.actions)
    assert len(names) == 3 and arm.animation_data.action.name.endswith("v1")
    assert len(arm.animation_data.nla_tracks) == 2


def test_nla_strip_per_segment(fake):
    scene = bpy.context.scene
    scene.render.fps = 20
    add_text(scene, "a person waves", 2.0)
    add_text(scene, "a person jumps", 1.0)
    scene.ude.nla = True
    bpy.ops.ude.generate()
    arm = scene.ude.target
    track = arm.animation_data.nla_tracks["UDE segments"]
    spans = [(s.frame_start, s.frame_end, s.action_frame_start, s.action_frame_end) for s in track.strips]
    assert spans == [(1, 41, 1, 41), (41, 61, 41, 61)]
    assert [s.name for s in track.strips] == ["a person waves", "a person jumps"]
    assert arm.animation_data.action is None and track.strips[0].action.use_fake_user


def test_undo_takes_the_generation_back(fake):
    # The result lands from a timer, outside any operator: it pushes its own undo step.
    scene = bpy.context.scene
    add_text(scene, seconds=1.0)
    bpy.ops.ed.undo_push(message="before")
    request = ops.build_request(bpy.context)
    ops.start(request, ops.make_work(request)).thread.join(5)
    drain()
    assert "SMPL" in bpy.data.objects
    bpy.ops.ed.undo()
    assert "SMPL" not in bpy.data.objects and not bpy.data.actions
    bpy.ops.ed.redo()
    assert bpy.data.objects["SMPL"].animation_data.action is not None


def test_worker_path_applies_on_the_main_thread(fake):
    scene = bpy.context.scene
    add_text(scene, seconds=1.0)
    job = ops.start(ops.build_request(bpy.context), ops.make_work(ops.build_request(bpy.context)))
    assert status().running
    with pytest.raises(RuntimeError, match="already running"):
        bpy.ops.ude.generate()  # pressed twice
    job.thread.join(5)
    drain()
    assert not status().running and not status().error
    assert scene.ude.target.animation_data.action is not None
    assert "frames 1-24" in status().info  # 1 s at the factory 24 fps


def test_cancel_stops_within_a_second_and_leaves_the_scene_alone(fake, monkeypatch):
    slow = tb.use_fake_pipeline(monkeypatch, delay=30.0)
    scene = bpy.context.scene
    add_text(scene, seconds=1.0)
    before = (set(bpy.data.objects.keys()), set(bpy.data.actions.keys()), scene.frame_end)
    request = ops.build_request(bpy.context)
    job = ops.start(request, ops.make_work(request))
    time.sleep(0.2)
    t = time.perf_counter()
    assert bpy.ops.ude.cancel() == {"FINISHED"}
    assert not status().running  # the UI is free at once
    job.thread.join(1.0)
    assert not job.thread.is_alive() and time.perf_counter() - t < 1.0
    assert ops._drain() is None
    assert (set(bpy.data.objects.keys()), set(bpy.data.actions.keys()), scene.frame_end) == before
    assert slow.calls  # it did start


def test_target_deleted_or_renamed_while_generating(fake):
    scene = bpy.context.scene
    add_text(scene, seconds=1.0)
    arm = tb.mixamo_apose()
    scene.ude.target = arm
    request = ops.build_request(bpy.context)
    ops.start(request, ops.make_work(request)).thread.join(5)
    arm.name = "Renamed"
    drain()
    assert not status().error and bpy.data.objects["Renamed"].animation_data.action is not None
    request = ops.build_request(bpy.context)
    job = ops.start(request, ops.make_work(request))
    job.thread.join(5)
    n_actions = len(bpy.data.actions)
    bpy.data.objects.remove(bpy.data.objects["Renamed"])
    drain()
    assert "deleted while generating" in status().error and "\n" not in status().error
    assert len(bpy.data.actions) == n_actions  # nothing half-written left behind


def test_an_exception_in_the_worker_becomes_one_readable_line(fake, monkeypatch):
    def broken(segments, options, progress=None, cancel=None):
        raise ValueError("tensor shapes do not match")

    monkeypatch.setattr(fake, "generate", broken)
    add_text(bpy.context.scene, seconds=1.0)
    request = ops.build_request(bpy.context)
    ops.start(request, ops.make_work(request)).thread.join(5)
    drain()
    assert status().error == "internal error (ValueError: tensor shapes do not match)"
    assert not status().running and "SMPL" not in bpy.data.objects
    with pytest.raises(RuntimeError, match="internal error"):
        bpy.ops.ude.generate()  # the synchronous path says the same


@pytest.mark.parametrize("setup,match", [
    ("nothing", "add a text or audio segment"),
    ("no_bones", "no recognisable humanoid bones"),
    ("empty_prompt", "segment 1: empty prompt"),
    ("missing_file", "not found"),
])
def test_bad_input_gets_one_line(fake, setup, match):
    scene = bpy.context.scene
    if setup == "no_bones":
        add_text(scene)
        obj = blender_rig.build_armature("Plain", np.array([[0, 0, 0], [0, 0, 1.0]]), np.array([[0, 0, 1.0], [0, 0, 2]]),
                                         ["Bone", "Bone.001"], [-1, 0], scene.collection)
        scene.ude.target = obj
    elif setup == "empty_prompt":
        add_text(scene, prompt="  ")
    elif setup == "missing_file":
        item = scene.ude.segments.add()
        item.kind, item.source, item.filepath = "AUDIO", "FILE", "/nonexistent/song.wav"
    with pytest.raises(RuntimeError, match=match) as e:
        bpy.ops.ude.generate()
    assert status().error.count("\n") == 0 and match.split()[0] in status().error
    assert not fake.calls and "SMPL" not in bpy.data.objects
    del e


def test_mapping_table_detect_save_and_load(fake, monkeypatch, tmp_path):
    from ude_blender import prefs

    monkeypatch.setattr(prefs, "user_dir", lambda sub="", create=True: str(tmp_path / sub))
    scene = bpy.context.scene
    arm = tb.mixamo_apose(prefix="")
    scene.ude.target = arm
    assert bpy.ops.ude.detect_mapping() == {"FINISHED"}
    table = props.rig_bones(arm.ude_rig)
    assert arm.ude_rig.preset == "mixamo" and table["L_Shoulder"] == "LeftArm" and len(table) == 22
    arm.ude_rig.bones["L_Wrist"].bone = ""  # the user drops a joint
    bpy.ops.ude.save_preset(name="No Hands")
    assert (tmp_path / "rig_presets" / "no_hands.json").is_file()
    props.fill_rig(arm.ude_rig, {})
    bpy.ops.ude.load_preset(preset="no_hands")
    assert "L_Wrist" not in props.rig_bones(arm.ude_rig) and props.rig_bones(arm.ude_rig)["Pelvis"] == "Hips"
    # the edited table is what Generate uses
    add_text(scene, seconds=1.0)
    bpy.ops.ude.generate()
    paths = {f.data_path for f in keys.action_fcurves(arm.animation_data.action)}
    assert 'pose.bones["LeftForeArm"].rotation_quaternion' in paths
    assert 'pose.bones["LeftHand"].rotation_quaternion' not in paths


def test_writing_10000_frames_of_24_bones_is_fast(fake):
    arm = blender_rig.create_smpl_armature(bpy.context.scene.collection, body="NONE")
    m = ap.smpl_mapping(arm.data.bones.keys())
    p = ap.prepare(arm, m)
    poses, trans = tb.smooth_motion(10_000)
    t0 = time.perf_counter()
    s = retarget.solve(p, poses, trans)
    channels = retarget.channels(p, s)
    t1 = time.perf_counter()
    spent = []
    for attempt in range(2):  # best of two, in CPU time: the test machine is shared
        writer = keys.ActionWriter(arm, f"speed {attempt}")
        t2 = time.process_time()
        n = writer.write(channels, np.arange(1, 10_001))
        spent.append(time.process_time() - t2)
    keys.assign(writer)
    print(f"\nretarget 10000 x 24: {t1 - t0:.3f} s; writing {n} keys ({len(channels)} F-curves): "
          f"{min(spent):.3f} CPU s")
    assert n == 10_000 * (24 * 4 + 3)
    assert min(spent) < 0.5
    bpy.context.scene.frame_set(9000)
    q = np.array(arm.pose.bones["L_Elbow"].rotation_quaternion)
    np.testing.assert_allclose(np.abs(q @ channels_at(channels, "L_Elbow", 8999)), 1.0, atol=1e-5)


def channels_at(channels, bone, i):
    q = [c.values[i] for c in channels if c.bone == bone and c.prop == "rotation_quaternion"]
    return np.array(q) / np.linalg.norm(q)


def fake_smpl_model(path):
    """An SMPL-format model file (smplx's npz layout) with a tiny body: the stand-in's."""
    from ude_blender.pure import smpl_rig

    heads, tails = smpl_rig.bone_layout()
    body = smpl_rig.stand_in_body(heads, tails)
    joints = smpl_rig.rest_joints() + [0.0, -0.3, 0.0]  # SMPL's template floats a little off the floor
    verts = np.concatenate([body.vertices @ retarget.Y_UP_TO_Z_UP + [0.0, -0.3, 0.0], joints])
    v = len(verts)
    weights = np.zeros((v, 24))
    weights[np.arange(len(body.joint)), body.joint] = 0.7
    weights[np.arange(len(body.joint)), np.array(tb.PARENTS_OR_SELF)[body.joint]] += 0.3
    weights[len(body.joint) + np.arange(24), np.arange(24)] = 1.0
    regressor = np.zeros((24, v))
    regressor[np.arange(24), len(body.joint) + np.arange(24)] = 1.0
    tris = [f for face in body.faces for f in ([face] if len(face) == 3 else [face[:3], (face[0], face[2], face[3])])]
    np.savez(path, v_template=verts, shapedirs=np.zeros((v, 3, 10)), posedirs=np.zeros((v, 3, 207)),
             J_regressor=regressor, kintree_table=np.array([[-1] + list(tb.PARENTS[1:]), list(range(24))]),
             weights=weights, f=np.array(tris))
    return path


def test_skinned_smpl_body_from_the_users_model_file(fake, tmp_path):
    pytest.importorskip("smplx")
    from ude_blender import prefs

    fake_smpl_model(tmp_path / "SMPL_NEUTRAL.npz")  # found by its folder below
    scene = bpy.context.scene
    scene.ude.body = "SMPL"
    add_text(scene, seconds=1.0)
    with pytest.raises(RuntimeError, match="no SMPL model file set"):
        bpy.ops.ude.generate()  # no preferences: no model file
    arm = blender_rig.create_smpl_armature(scene.collection, body="SMPL", smpl_model=str(tmp_path))
    (mesh,) = [c for c in arm.children if c.type == "MESH"]
    assert len(mesh.data.vertices) == 500 and len(mesh.vertex_groups) == 24  # the fake body + 24 joint vertices
    weights = [sorted(np.round([g.weight for g in v.groups], 3).tolist()) for v in mesh.data.vertices]
    assert [0.3, 0.7] in weights and [1.0] in weights  # blended skinning weights carried over
    z = [v.co.z for v in mesh.data.vertices]
    assert min(z) == pytest.approx(0.0, abs=1e-5)  # lifted onto the floor with its bones
    assert arm.data.bones["Head"].head_local.z > 1.4
    del prefs


class CheckingLayout:
    """Stands in for UILayout (panels cannot draw headless): every property and operator a
    draw function names must exist, so a typo fails here rather than in the user's sidebar."""

    def __init__(self, log):
        self.log = log

    def __getattr__(self, name):
        def call(*args, **kw):
            if name in ("prop", "prop_search", "prop_enum"):
                data, prop = args[0], args[1]
                assert prop in data.bl_rna.properties, f"{data} has no property {prop}"
                if name == "prop_search":
                    assert args[3] in args[2].bl_rna.properties, f"{args[2]} has no collection {args[3]}"
            elif name == "template_list":
                for data, prop in ((args[2], args[3]), (args[4], args[5])):
                    assert prop in data.bl_rna.properties, f"{data} has no property {prop}"
            elif name == "operator":
                module, op = args[0].split(".")
                rna = getattr(getattr(bpy.ops, module), op).get_rna_type()
                self.log.append(args[0])
                return OperatorArgs(rna)
            return CheckingLayout(self.log)
        return call


class OperatorArgs:
    def __init__(self, rna):
        object.__setattr__(self, "rna", rna)

    def __setattr__(self, key, value):
        assert key in self.rna.properties, f"{self.rna.identifier} has no property {key}"


def test_panels_draw_with_every_state(fake):
    import types

    from ude_blender import prefs, ui

    scene = bpy.context.scene
    status().error = "something went wrong " * 5
    log = []
    for setup in ("empty", "segments", "armature", "running"):
        if setup == "segments":
            add_text(scene)
            item = scene.ude.segments.add()
            item.kind, item.source = "AUDIO", "STRIP"
            scene.sequence_editor_create()
            scene.ude.active_segment = 1
            scene.ude.decoder = "dmd"
        elif setup == "armature":
            scene.ude.target = tb.mixamo_apose()
            bpy.ops.ude.detect_mapping()
        elif setup == "running":
            status().running, status().error = True, ""
        for panel in (ui.UDE_PT_main, ui.UDE_PT_output, ui.UDE_PT_mapping):
            if panel is ui.UDE_PT_mapping and not panel.poll(bpy.context):
                continue
            panel.draw(types.SimpleNamespace(layout=CheckingLayout(log)), bpy.context)
        for i, seg in enumerate(scene.ude.segments):
            ui.UDE_UL_segments.draw_item(None, bpy.context, CheckingLayout(log), scene.ude, seg, 0, None, "", i)
    bone = scene.ude.target.ude_rig.bones[0]
    ui.UDE_UL_bones.draw_item(None, bpy.context, CheckingLayout(log), None, bone, 0, None, "", 0)
    prefs.UDE_AddonPreferences.draw(types.SimpleNamespace(layout=CheckingLayout(log), cpu_torch=True,
                                                          bl_rna=prefs.UDE_AddonPreferences.bl_rna), bpy.context)
    assert {"ude.generate", "ude.cancel", "ude.segment_add", "ude.detect_mapping", "ude.save_preset",
            "ude.install_dependencies"} <= set(log)
    status().running = False


def test_the_model_loads_in_the_background_once_and_generate_finds_it(fake, monkeypatch):
    import threading

    from ude_blender import ops
    from ude_blender.pure import engine

    loads, release = [], threading.Event()

    def slow_load(model_dir=None):  # stands in for seconds of torch and model loading
        loads.append(model_dir)
        release.wait(10)
        return fake

    monkeypatch.setattr(engine, "load_pipeline", slow_load)
    engine.forget_pipelines()
    monkeypatch.setattr(ops.SESSION, "preload", None)
    task = ops.preload("")
    assert ops.preload("") is task and task.thread.is_alive()  # started once, off the main thread
    release.set()
    assert [m.kind for m in task.wait(10)] == ["done"] and loads == [None]
    assert engine.pipeline(None) is fake and loads == [None]  # Generate reuses it: no second load
