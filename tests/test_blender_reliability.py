"""The add-on under stress, in the bpy 5.0 module: the file closed or saved while generating,
Generate pressed again, crashes in the worker and while applying, Cancel, renamed bones,
warnings reaching the user, and memory over repeated generations with the real engine."""

from __future__ import annotations

import gc
import os
import time

import numpy as np
import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

import ude_blender  # noqa: E402
from ude_blender.pure import engine
from ude_blender import keys, ops


from test_blender_support import add_text, addon, fake, relay, status  # noqa: E402,F401  (shared fixtures)


drain = tb.drain


def start_job():
    request = ops.build_request(bpy.context)
    return ops.start(request, ops.make_work(request))


def animated_target():
    """A Mixamo rig with an action of its own, on a scene with a frame range of its own."""
    arm = tb.mixamo_apose()
    bone = arm.pose.bones["mixamorig:LeftArm"]
    bone.rotation_quaternion = (0.9, 0.1, 0.2, 0.3)
    bone.keyframe_insert("rotation_quaternion", frame=5)
    scene = bpy.context.scene
    scene.ude.target = arm
    scene.frame_start, scene.frame_end = 3, 33
    return arm


def snapshot(arm=None):
    scene = bpy.context.scene
    state = {"objects": sorted(bpy.data.objects.keys()), "actions": sorted(bpy.data.actions.keys()),
             "range": (scene.frame_start, scene.frame_end)}
    if arm is not None:
        ad = arm.animation_data
        state["active"] = ad.action.name if ad and ad.action else None
        state["tracks"] = [(t.name, [s.name for s in t.strips]) for t in ad.nla_tracks] if ad else []
        state["keys"] = [tuple(k.co) for a in bpy.data.actions for f in keys.action_fcurves(a)
                         for k in f.keyframe_points]
    return state


def generates_fine():
    """Blender is still usable: a plain Generate works and makes an action."""
    scene = bpy.context.scene
    scene.ude.variations, scene.ude.nla = 1, False
    if not len(scene.ude.segments):
        add_text(scene)
    n = len(bpy.data.actions)
    assert bpy.ops.ude.generate() == {"FINISHED"}
    assert len(bpy.data.actions) == n + 1 and not status().error


# --- the file closed or saved while generating --------------------------------------------

def test_closing_the_file_while_generating_cancels_it(fake, monkeypatch):
    tb.use_fake_pipeline(monkeypatch, delay=30.0)
    add_text(bpy.context.scene)
    job = start_job()
    time.sleep(0.1)
    t = time.perf_counter()
    bpy.ops.wm.read_homefile(use_empty=True)  # File > New: load_pre fires
    job.thread.join(2.0)
    assert not job.thread.is_alive() and time.perf_counter() - t < 2.0
    assert ops._drain() is None and not ops.SESSION.busy() and not status().running
    assert "file was closed" in status().info and not status().error
    assert not bpy.data.actions and not [o for o in bpy.data.objects if o.type == "ARMATURE"]
    tb.use_fake_pipeline(monkeypatch)
    generates_fine()


def test_saving_while_generating_keeps_the_result(fake, monkeypatch, tmp_path):
    tb.use_fake_pipeline(monkeypatch, delay=0.5)
    scene = bpy.context.scene
    arm = animated_target()
    add_text(scene)
    blend = str(tmp_path / "scene.blend")
    job = start_job()
    bpy.ops.wm.save_as_mainfile(filepath=blend)  # saved half way: the result still lands
    job.thread.join(5)
    drain()
    assert not status().error and arm.animation_data.action.name.startswith("UDE")
    assert bpy.data.is_dirty  # the saved file does not have it yet; the next save does
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=blend)
    assert bpy.data.objects["Mixamo"].animation_data.action.name.startswith("UDE")


# --- pressed twice, crashes ---------------------------------------------------------------

def test_generate_pressed_twice_and_while_a_cancel_is_still_stopping(fake, monkeypatch):
    scene = bpy.context.scene
    add_text(scene)

    def stubborn(segments, options, progress=None, cancel=None):
        time.sleep(0.6)  # a step that does not look at Cancel
        raise tb.Cancelled()

    tb.use_fake_pipeline(monkeypatch)
    monkeypatch.setattr(engine.pipeline(None), "generate", stubborn)
    job = start_job()
    with pytest.raises(RuntimeError, match="already running"):
        bpy.ops.ude.generate()
    assert bpy.ops.ude.cancel() == {"FINISHED"}
    with pytest.raises(RuntimeError, match="still stopping"):
        bpy.ops.ude.generate()
    job.thread.join(5)
    monkeypatch.undo()
    tb.use_fake_pipeline(monkeypatch)
    generates_fine()


@pytest.mark.parametrize("error, line", [
    (ValueError("tensor shapes do not match"), "internal error (ValueError: tensor shapes do not match)"),
    (MemoryError(), "out of memory"),
    (RecursionError("maximum recursion depth exceeded"), "internal error (RecursionError"),
])
def test_a_crash_in_the_worker_leaves_blender_usable(fake, monkeypatch, error, line):
    arm = animated_target()
    add_text(bpy.context.scene)
    before = snapshot(arm)

    def broken(segments, options, progress=None, cancel=None):
        raise error

    monkeypatch.setattr(fake, "generate", broken)
    start_job().thread.join(5)
    drain()
    assert status().error.startswith(line) and "\n" not in status().error and not status().running
    assert snapshot(arm) == before and not ops.SESSION.busy()
    monkeypatch.undo()
    tb.use_fake_pipeline(monkeypatch)
    generates_fine()


@pytest.mark.parametrize("where, fail_at", [("keys.assign", 2), ("keys.segment_strips", 1), ("keys.stash", 2)])
def test_a_failure_while_applying_leaves_the_scene_as_it_was(fake, monkeypatch, where, fail_at):
    scene = bpy.context.scene
    arm = animated_target()
    add_text(scene)
    add_text(scene, "a person jumps")
    scene.ude.nla = where == "keys.segment_strips"
    scene.ude.variations = 2
    before = snapshot(arm)
    real = getattr(keys, where.split(".")[1])
    calls = []

    def fails_late(*args, **kw):
        calls.append(1)
        if len(calls) == fail_at:  # with a variation already put in place
            raise RuntimeError("Blender refused")
        return real(*args, **kw)

    monkeypatch.setattr(keys, where.split(".")[1], fails_late)
    start_job().thread.join(5)
    drain()
    assert status().error == "internal error (RuntimeError: Blender refused)"
    assert snapshot(arm) == before
    monkeypatch.undo()
    tb.use_fake_pipeline(monkeypatch)
    generates_fine()


def test_cancel_leaves_an_animated_target_as_it_was(fake, monkeypatch):
    tb.use_fake_pipeline(monkeypatch, delay=30.0)
    arm = animated_target()
    add_text(bpy.context.scene)
    before = snapshot(arm)
    job = start_job()
    time.sleep(0.1)
    assert bpy.ops.ude.cancel() == {"FINISHED"}
    job.thread.join(1.0)
    assert ops._drain() is None and snapshot(arm) == before and status().info == "cancelled"


def test_bones_renamed_while_generating(fake):
    arm = animated_target()
    add_text(bpy.context.scene)
    assert bpy.ops.ude.detect_mapping() == {"FINISHED"}
    job = start_job()
    job.thread.join(5)
    arm.data.bones["mixamorig:LeftForeArm"].name = "elbow_renamed"
    before = snapshot(arm)
    drain()
    assert "no bone 'mixamorig:LeftForeArm' (renamed or deleted?)" in status().error
    assert "\n" not in status().error and snapshot(arm) == before


def test_the_truncation_warning_reaches_the_user(fake, relay, monkeypatch):
    from ude_core.conditions import text as T

    real = fake.generate

    def encodes(segments, options, progress=None, cancel=None):
        T.clean_prompts([s.prompt for s in segments if s.kind == "text"])  # warns like the encoders
        return real(segments, options, progress, cancel)

    monkeypatch.setattr(fake, "generate", encodes)
    add_text(bpy.context.scene, prompt="walk in a circle " * 400)
    start_job().thread.join(5)
    drain()  # the worker's path
    assert not status().error and "only the first 4000 are read" in status().info
    assert bpy.ops.ude.generate() == {"FINISHED"}  # the synchronous path
    assert "only the first 4000 are read" in status().info


def test_the_batch_prints_the_truncation_warning(fake, monkeypatch, tmp_path, capsys):
    from ude_blender import batch
    from ude_core.conditions import text as T

    real = fake.generate

    def encodes(segments, options, progress=None, cancel=None):
        T.clean_prompts([s.prompt for s in segments if s.kind == "text"])
        return real(segments, options, progress, cancel)

    monkeypatch.setattr(fake, "generate", encodes)
    out = tmp_path / "long.npz"
    assert batch.main(["--text", "walk in a circle " * 400, "--seconds", "1", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.startswith("  warning: prompt 'walk in a circle") and "only the first 4000" in line
               for line in lines), lines


@pytest.mark.parametrize("bones", [[], ["Bone", "Bone.001", "Bone.002"]])
def test_a_rig_with_no_recognisable_bones(fake, bones):
    from ude_blender import blender_rig

    scene = bpy.context.scene
    add_text(scene)
    if bones:
        n = len(bones)
        heads = np.array([[0, 0, i] for i in range(n)], float)
        obj = blender_rig.build_armature("Plain", heads, heads + [0, 0, 1.0], bones, [-1] + list(range(n - 1)),
                                         scene.collection)
    else:
        obj = bpy.data.objects.new("Empty rig", bpy.data.armatures.new("Empty rig"))
        scene.collection.objects.link(obj)
    scene.ude.target = obj
    before = snapshot()
    with pytest.raises(RuntimeError, match="no recognisable humanoid bones"):
        bpy.ops.ude.generate()
    assert "\n" not in status().error and snapshot() == before and not fake.calls


# --- memory over repeated generations with the real engine ------------------------------

def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def test_repeated_generations_do_not_grow_memory(addon, monkeypatch, tmp_path):
    """Ten generations, half through the worker thread, with the real pipeline on a tiny
    random model (text through a stand-in encoder, and real audio features). Each new action
    is deleted again and the undo stack kept short: what is left to grow is a leak."""
    if not os.path.exists("/proc/self/statm"):
        pytest.skip("needs /proc to read the memory in use")
    pytest.importorskip("torch", reason="the real engine needs torch (no CPU wheel for this Python here)")
    import test_reliability as tr
    from ude_core.conditions import text as T
    from ude_core.inference.pipeline import UDEPipeline

    bpy.ops.wm.read_factory_settings(use_empty=True)
    monkeypatch.setattr(T, "load_text_encoder", lambda encoder_id, weights=None: tr.WordEncoder())
    pipe = UDEPipeline.load(tr.make_tiny_bundle(tmp_path / "tiny"))
    engine.forget_pipelines()
    monkeypatch.setattr(engine, "load_pipeline", lambda model_dir=None: pipe)
    scene = bpy.context.scene
    add_text(scene, seconds=2.0)
    song = tb.make_wav(tmp_path / "song.wav", 2.0, clicks=(0.5, 1.0, 1.5))
    item = scene.ude.segments.add()
    item.kind, item.source, item.filepath = "AUDIO", "FILE", song
    arm = scene.ude.target = tb.mixamo_apose()
    edit = bpy.context.preferences.edit
    monkeypatch.setattr(edit, "undo_steps", 2)  # each step holds a copy of what changed

    def once(i):
        if i % 2:
            start_job().thread.join(30)
            drain()
        else:
            assert bpy.ops.ude.generate() == {"FINISHED"}
        assert len(bpy.data.actions) == 1 and not status().error, status().error
        arm.animation_data.action = None
        bpy.data.actions.remove(bpy.data.actions[0])

    for i in range(3):  # warm up: first calls allocate caches (librosa, torch, numba)
        once(i)
    gc.collect()
    base = rss_mb()
    for i in range(10):
        once(i)
    gc.collect()
    grown = rss_mb() - base
    print(f"\nRSS {base:.1f} MB after 3 generations, {base + grown:.1f} MB after 10 more ({grown:+.1f} MB)")
    assert grown < 15, f"memory grew by {grown:.1f} MB over 10 generations"
    engine.forget_pipelines()
