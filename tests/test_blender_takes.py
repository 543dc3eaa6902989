"""Takes in the bpy module: the take list of a generation, Play, Keep (delete or stash the
others), More Takes through the worker thread, Regenerate Segment keeping the earlier
segments' keys exactly, and all of it after the .blend is saved and opened again."""

from __future__ import annotations

import json

import numpy as np
import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

from ude_blender import keys, ops  # noqa: E402
from ude_blender.pure import takes as tk  # noqa: E402

from test_blender_support import add_text, addon, all_keys, fake, status  # noqa: E402,F401  (shared fixtures)


def stash_strips(obj):
    """(track name, strip name, action) of every NLA strip of the object."""
    ad = obj.animation_data
    return [(t.name, s.name, s.action) for t in ad.nla_tracks for s in t.strips] if ad else []


def generate_takes(n=3, rig=None, seconds=1.0, prompts=("a person waves",)):
    scene = bpy.context.scene
    for prompt in prompts:
        add_text(scene, prompt, seconds)
    scene.ude.variations = n
    if rig is not None:
        scene.ude.target = rig
    assert bpy.ops.ude.generate() == {"FINISHED"}
    return scene.ude.target


def test_a_generation_makes_a_take_list_on_the_armature(fake):
    arm = generate_takes(3)
    items = arm.ude_takes.items
    assert [it.name for it in items] == ["UDE a person waves v1", "UDE a person waves v2", "UDE a person waves v3"]
    assert [it.action.name for it in items] == [it.name for it in items]  # by pointer, not by name
    assert arm.animation_data.action == items[0].action and arm.ude_takes.active == 0
    assert {s[2] for s in stash_strips(arm)} == {items[1].action, items[2].action}
    items[1].action.name = "my favourite"  # renaming the action keeps the take
    assert arm.ude_takes.items[1].action.name == "my favourite"
    # a new Generate replaces the list with its own takes (the old actions stay, stashed)
    old = [it.action for it in items]
    generate_takes(2)
    assert [it.action for it in arm.ude_takes.items] != old and len(arm.ude_takes.items) == 2
    assert all(keys.on_nla(arm, a) for a in old)


def test_use_plays_a_take_and_never_doubles_the_stash(fake):
    scene = bpy.context.scene
    rig = tb.mixamo_apose()
    rig.animation_data_create().action = mine = bpy.data.actions.new("my walk")
    arm = generate_takes(3, rig=rig)
    takes = [it.action for it in arm.ude_takes.items]
    assert keys.on_nla(arm, mine)  # the animation that was there is stashed, as always
    assert bpy.ops.ude.take_use(index=2) == {"FINISHED"}
    assert arm.animation_data.action == takes[2] and arm.ude_takes.active == 2
    tracks = len(arm.animation_data.nla_tracks)
    for i in (0, 1, 2, 0, 2):
        bpy.ops.ude.take_use(index=i)
        assert arm.animation_data.action == takes[i]
    assert len(arm.animation_data.nla_tracks) == tracks  # each take is on the NLA once, the first too
    assert all(keys.on_nla(arm, a) for a in takes + [mine])
    if keys.SLOTTED:
        assert arm.animation_data.action_slot == takes[2].slots[0]
    scene.frame_set(10)
    q = np.array(arm.pose.bones["mixamorig:LeftArm"].rotation_quaternion)
    bpy.ops.ude.take_use(index=0)
    scene.frame_set(10)
    assert np.abs(q - np.array(arm.pose.bones["mixamorig:LeftArm"].rotation_quaternion)).max() > 1e-3


@pytest.mark.parametrize("discard", [True, False])
def test_keep_deletes_or_stashes_the_others(fake, discard):
    rig = tb.mixamo_apose()
    rig.animation_data_create().action = mine = bpy.data.actions.new("my walk")
    arm = generate_takes(3, rig=rig)
    takes = [it.action for it in arm.ude_takes.items]
    names = [a.name for a in takes]
    assert bpy.ops.ude.take_keep(index=1, discard_others=discard) == {"FINISHED"}
    assert arm.animation_data.action == takes[1]
    assert [it.action for it in arm.ude_takes.items] == [takes[1]] and arm.ude_takes.active == 0
    assert bpy.data.actions.get("my walk") is mine and keys.on_nla(arm, mine)  # never the user's own
    strips = stash_strips(arm)
    if discard:
        assert set(bpy.data.actions.keys()) == {"my walk", names[1]}
        assert all(a is not None for _, _, a in strips)  # no strip left pointing at nothing
    else:
        for i in (0, 2):
            assert (keys.STASH_TRACK, names[i], takes[i]) in strips  # on the NLA with their names
        assert sum(a == takes[0] for _, _, a in strips) == 1
    # More Takes continues the numbering past the takes that were made
    assert bpy.ops.ude.take_more(count=1) == {"FINISHED"}
    assert [it.name for it in arm.ude_takes.items][-1] == "UDE a person waves v4"


def test_more_takes_in_the_worker_thread_same_request_new_seed(fake, monkeypatch):
    scene = bpy.context.scene
    scene.ude.seed = 5
    arm = generate_takes(2, prompts=("a person waves", "a person jumps"))
    first = arm.ude_takes.items[0].action
    # the panel is edited afterwards: More Takes still makes takes of the same request
    scene.ude.segments[0].prompt = "something else"
    scene.ude.decoder = "dmd"
    slow = tb.use_fake_pipeline(monkeypatch, delay=0.5)
    assert bpy.ops.ude.take_more(count=2, threaded=True) == {"FINISHED"}
    assert ops.SESSION.busy() and status().running
    assert bpy.ops.ude.take_more.poll() and "already running" in _error_of(lambda: bpy.ops.ude.take_more(count=1))
    tb.run_timer(ops._drain)
    assert not status().running and not status().error, status().error
    (segments, options), = slow.calls
    assert [s.prompt for s in segments] == ["a person waves", "a person jumps"]
    assert options.seed == 6 and options.samples == 2 and options.decoder == "vq"
    items = arm.ude_takes.items
    assert [it.name for it in items] == [f"UDE a person waves v{i}" for i in (1, 2, 3, 4)]
    assert [it.seed for it in items] == [5, 5, 6, 6]
    assert arm.animation_data.action == items[2].action and arm.ude_takes.active == 2
    assert keys.on_nla(arm, first) and items[3].action.use_fake_user
    bpy.ops.ude.take_more(count=1)
    assert items[-1].seed == 7


def _error_of(call) -> str:
    try:
        call()
    except RuntimeError as e:
        return str(e)
    return ""


def test_regenerate_keeps_the_earlier_segments_keys_exactly(fake):
    scene = bpy.context.scene
    scene.render.fps = 24  # not the model's 20: scene frames fall between motion frames
    rig = tb.mixamo_apose()
    arm = generate_takes(2, rig=rig, seconds=1.0, prompts=("a person walks", "a person waves", "a person bows"))
    bpy.ops.ude.take_use(index=1)
    source = arm.ude_takes.items[1].action
    before = all_keys(source)
    scene.ude.segments[1].prompt = "a person waves with both hands"  # an edited prompt
    assert bpy.ops.ude.segment_regenerate(index=1, seed=9) == {"FINISHED"}, status().error
    (tokens, segments, index, options, seed, previous, take), = fake.regenerated
    assert tokens == list(source["ude_tokens"]) and index == 1 and seed == 9
    assert [s.prompt for s in segments] == ["a person walks", "a person waves with both hands", "a person bows"]
    assert [s.prompt for s in previous] == ["a person walks", "a person waves", "a person bows"]
    assert take == 1 and options.samples == 2  # the second of two samples: the decoder's own seed
    new = arm.ude_takes.items[-1]
    assert arm.animation_data.action == new.action and new.seed == 9 and new.name.endswith("v3")
    after = all_keys(new.action)
    boundary = 1 + 24  # segment 2 starts 1 s after frame 1
    assert set(after) == set(before)
    for channel, old in before.items():
        got = after[channel]
        kept = old[old[:, 0] < boundary]
        assert np.array_equal(got[got[:, 0] < boundary], kept), channel  # bit for bit
    moved = [c for c in before if len(before[c]) > 1 and
             np.abs(after[c][after[c][:, 0] >= boundary, 1] - before[c][before[c][:, 0] >= boundary, 1]).max() > 1e-3]
    assert moved  # and the segment (with those after it) is new motion
    doc = json.loads(new.action["ude_provenance"])
    assert doc["blender"]["regenerated_segment"] == 2
    # the source take is untouched
    assert all(np.array_equal(all_keys(source)[c], before[c]) for c in before)
    # the new take's segment 2 carries its seed: segment 3 of it regenerates without a word
    assert bpy.ops.ude.segment_regenerate(index=2) == {"FINISHED"}, status().error
    (_, _, index, _, seed, previous, _) = fake.regenerated[-1]
    assert index == 2 and previous[1].seed == 9 and seed == 10  # a seed no take has used
    third = all_keys(arm.ude_takes.items[-1].action)
    assert all(np.array_equal(third[c][third[c][:, 0] < 49], after[c][after[c][:, 0] < 49]) for c in after)


def test_regenerate_refuses_an_edited_earlier_segment(fake):
    scene = bpy.context.scene
    generate_takes(1, prompts=("a person walks", "a person waves"))
    scene.ude.segments[0].prompt = "a person runs"
    with pytest.raises(RuntimeError, match="segment 1 was edited"):
        bpy.ops.ude.segment_regenerate(index=1)
    assert "\n" not in status().error and not fake.regenerated
    with pytest.raises(RuntimeError, match="segment 5"):
        scene.ude.segments.clear()
        bpy.ops.ude.segment_regenerate(index=4)


def test_takes_survive_save_and_reload(fake, tmp_path):
    scene = bpy.context.scene
    arm = generate_takes(2, prompts=("a person walks", "a person waves"))
    bpy.ops.ude.take_use(index=1)
    want = {it.name: all_keys(it.action) for it in arm.ude_takes.items}
    path = tmp_path / "takes.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    scene = bpy.context.scene
    arm = scene.ude.target
    items = arm.ude_takes.items
    assert [it.name for it in items] == list(want) and arm.ude_takes.active == 1
    assert arm.animation_data.action == items[1].action
    assert all(np.array_equal(all_keys(it.action)[c], want[it.name][c]) for it in items for c in want[it.name])
    scene.ude.segments.clear()  # the request comes from the take itself
    assert bpy.ops.ude.take_more(count=1) == {"FINISHED"}
    assert [s.prompt for s in fake.calls[-1][0]] == ["a person walks", "a person waves"]
    assert bpy.ops.ude.segment_regenerate(index=1, seed=3) == {"FINISHED"}
    assert len(arm.ude_takes.items) == 4 and fake.regenerated[-1][2] == 1


@pytest.mark.parametrize("call,match", [
    (lambda: bpy.ops.ude.take_use(index=7), "has no take 7"),
    (lambda: bpy.ops.ude.take_keep(index=3), "has no take 3"),
    (lambda: bpy.ops.ude.segment_regenerate(index=2), "segment 3: the take has 1"),
])
def test_bad_take_input_is_one_line(fake, call, match):
    generate_takes(2)
    with pytest.raises(RuntimeError, match=match) as e:
        call()
    assert str(e.value).count("\n") <= 1  # Blender adds "Error: " and a newline


def test_without_takes_or_with_a_deleted_one(fake):
    arm = tb.mixamo_apose()
    bpy.context.scene.ude.target = arm
    with pytest.raises(RuntimeError, match="no takes: Generate first"):
        bpy.ops.ude.take_more(count=1)
    generate_takes(2, rig=arm)
    bpy.data.actions.remove(arm.ude_takes.items[1].action)
    with pytest.raises(RuntimeError, match="its action was deleted"):
        bpy.ops.ude.take_use(index=1)
    assert bpy.ops.ude.take_keep(index=0) == {"FINISHED"} and len(arm.ude_takes.items) == 1


def test_stored_request_round_trip_and_damage():
    from ude_core.inference.job import Options, Segment

    r = tk.StoredRequest((Segment("text", prompt="wave", seconds=2.0), Segment("audio", path="/a.wav", start=1.0)),
                         Options(seed=4, decoder="dmd", steps=10), (None, 12.5), ("wave", "a.wav"), 3.0, True)
    assert tk.load_request(tk.dump_request(r)) == r
    doc = json.loads(tk.dump_request(r))
    doc["options"]["from_the_future"] = 1  # a newer add-on's field is dropped
    assert tk.load_request(json.dumps(doc)) == r
    for bad in ("{", "[]", json.dumps({**doc, "segments": []}), json.dumps({**doc, "anchors": [None]})):
        with pytest.raises(tk.UDEError, match="the take"):
            tk.load_request(bad)
    assert tk.take_name("UDE x", 1, True) == "UDE x" and tk.take_name("UDE x", 1, False) == "UDE x v1"
    assert tk.boundary_frame([(1.0, 25.0), (25.0, 49.4)], 1) == 25.0
    assert tk.boundary_frame([(1.0, 25.2), (25.2, 49.4)], 1) == 26.0


def test_the_takes_panel_draws(fake):
    import types

    from test_blender_addon import CheckingLayout
    from ude_blender import ui

    assert not ui.UDE_PT_takes.poll(bpy.context)  # no takes yet: no panel
    arm = generate_takes(2)
    bpy.data.actions.remove(arm.ude_takes.items[1].action)
    log = []
    for running in (False, True):
        status().running = running
        assert ui.UDE_PT_takes.poll(bpy.context)
        ui.UDE_PT_takes.draw(types.SimpleNamespace(layout=CheckingLayout(log)), bpy.context)
    status().running = False
    for i, item in enumerate(arm.ude_takes.items):
        ui.UDE_UL_takes.draw_item(None, bpy.context, CheckingLayout(log), arm.ude_takes, item, 0, None, "", i)
    assert {"ude.take_keep", "ude.take_more", "ude.segment_regenerate", "ude.take_use"} <= set(log)


REAL = r'''
import json, sys
import bpy, numpy as np
import ude_blender
from ude_blender import keys, prefs
bpy.ops.wm.read_factory_settings(use_empty=True)
ude_blender.register()
prefs.get = lambda context=None: type("P", (), {{"model_dir": {model!r}, "smpl_model": ""}})()
scene = bpy.context.scene
scene.render.fps = 20
for prompt, seconds in (("a person walks", 1.0), ("a person waves", 0.8), ("a person bows", 0.6)):
    item = scene.ude.segments.add()
    item.kind, item.prompt, item.seconds = "TEXT", prompt, seconds
scene.ude.variations, scene.ude.seed = 2, 3
assert bpy.ops.ude.generate() == {{"FINISHED"}}
arm = scene.ude.target
bpy.ops.ude.take_use(index=1)
source = arm.ude_takes.items[1].action
def all_keys(a):
    return {{(f.data_path, f.array_index): keys.read_keys(f) for f in keys.action_fcurves(a)}}
before = all_keys(source)
assert bpy.ops.ude.segment_regenerate(index=1, seed=11) == {{"FINISHED"}}, bpy.context.window_manager.ude_status.error
new = arm.ude_takes.items[-1].action
after = all_keys(new)
boundary = 21
same = all(np.array_equal(after[c][after[c][:, 0] < boundary], before[c][before[c][:, 0] < boundary]) for c in before)
moved = max(np.abs(after[c][after[c][:, 0] >= boundary, 1] - before[c][before[c][:, 0] >= boundary, 1]).max()
            for c in before if len(before[c]) > 1)
doc = json.loads(new["ude_provenance"])
assert bpy.ops.ude.take_more(count=1) == {{"FINISHED"}}
print("REAL", json.dumps({{"same": bool(same), "moved": float(moved), "takes": len(arm.ude_takes.items),
                          "regenerated": doc.get("regenerated"), "seeds": [s["seed"] for s in doc["segments"]],
                          "licence": new["ude_licence"], "engine": new["ude_engine"]}}))
'''


def test_real_engine_takes_and_regenerate(tmp_path):
    """The real (untrained) engine behind the take operators, in its own process (as the
    batch's real-engine test, for the same reason: torch beside a render's LLVM)."""
    import os
    import subprocess
    import sys

    pytest.importorskip("torch", reason="the real engine needs torch")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": root}
    model = tmp_path / "model"
    r = subprocess.run([sys.executable, "-m", "ude_core.cli", "init", str(model)], capture_output=True,
                       text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-300:]
    r = subprocess.run([sys.executable, "-c", REAL.format(model=str(model))], capture_output=True, text=True,
                       timeout=400, env=env)
    lines = [line for line in r.stdout.splitlines() if line.startswith("REAL ")]
    assert r.returncode == 0 and lines, (r.stdout + r.stderr)[-3000:]
    got = json.loads(lines[-1][5:])
    assert got["same"] and got["moved"] > 1e-4 and got["takes"] == 4, got
    assert got["regenerated"] == 1 and got["seeds"][1] == 11 and got["engine"], got
