"""Provenance on every action the add-on writes, in the bpy module: the flat custom
properties and the whole record, on the action and on the armature that plays it; kept
in the .blend, in FBX (the object's properties) and in glTF (extras of the node and of
the animation)."""

from __future__ import annotations

import json

import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

from ude_blender import batch  # noqa: E402
from ude_blender.pure import provenance  # noqa: E402

from test_blender_support import add_text, addon, fake  # noqa: E402,F401  (shared fixtures)

FLAT = ("ude_model", "ude_model_version", "ude_licence", "ude_engine", "ude_seed", "ude_decoder", "ude_take",
        "ude_segments", "ude_segment_1", "ude_segment_2", "ude_provenance")


def generate(rig=None, variations=2, seed=4):
    scene = bpy.context.scene
    add_text(scene, "a person waves", 1.0)
    add_text(scene, "a person bows", 0.6)
    scene.ude.seed, scene.ude.variations = seed, variations
    if rig is not None:
        scene.ude.target = rig
    assert bpy.ops.ude.generate() == {"FINISHED"}
    return scene.ude.target


def test_every_take_carries_what_made_it(fake):
    arm = generate(tb.mixamo_apose())
    for i, item in enumerate(arm.ude_takes.items):
        a = item.action
        assert all(k in a for k in FLAT), [k for k in FLAT if k not in a]
        assert (a["ude_model"], a["ude_licence"], a["ude_seed"], a["ude_decoder"], a["ude_take"]) == (
            "stand-in", "CC BY-NC 4.0", 4, "vq", i)
        assert a["ude_segment_1"].startswith("text: a person waves (1 s, seed ")
        doc = json.loads(a["ude_provenance"])
        assert [s["prompt"] for s in doc["segments"]] == ["a person waves", "a person bows"]
        assert all(isinstance(s["seed"], int) for s in doc["segments"])
        assert doc["blender"] == {"rig": "Mixamo", "mapping": "mixamo", "take": i + 1, "sample": i,
                                  "samples": 2, "source": ""}
        assert doc["engine"]["version"] == a["ude_engine"]
    # the armature says what it plays, and follows the take in use
    assert arm["ude_provenance"] == arm.ude_takes.items[0].action["ude_provenance"]
    bpy.ops.ude.take_use(index=1)
    assert arm["ude_take"] == 1 and arm["ude_provenance"] == arm.ude_takes.items[1].action["ude_provenance"]
    assert "ude_contact_left_heel" not in provenance.KEYS  # the contacts' keys are left alone


def test_provenance_survives_save_and_reload(fake, tmp_path):
    arm = generate()
    want = {it.action.name: {k: it.action[k] for k in FLAT} for it in arm.ude_takes.items}
    on_object = {k: arm[k] for k in FLAT}
    path = tmp_path / "made.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    for name, props in want.items():
        action = bpy.data.actions[name]
        assert {k: action[k] for k in FLAT} == props
    arm = bpy.data.objects["SMPL"]
    assert {k: arm[k] for k in FLAT} == on_object


def test_fbx_and_gltf_exports_keep_it(fake, tmp_path):
    arm = generate(variations=1)
    scene = bpy.context.scene
    record = arm["ude_provenance"]
    fbx, gltf = tmp_path / "m.fbx", tmp_path / "m.gltf"
    batch.export(arm, scene, str(fbx))
    batch.export(arm, scene, str(gltf))
    doc = json.loads(gltf.read_text())
    (node,) = [n for n in doc["nodes"] if n.get("name") == "SMPL"]
    assert node["extras"]["ude_licence"] == "CC BY-NC 4.0" and node["extras"]["ude_provenance"] == record
    (anim,) = doc["animations"]
    assert anim["extras"]["ude_provenance"] == record and anim["extras"]["ude_seed"] == 4
    for path in (fbx, gltf):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        if path.suffix == ".fbx":
            bpy.ops.import_scene.fbx(filepath=str(path))
        else:
            bpy.ops.import_scene.gltf(filepath=str(path))
        (back,) = [o for o in bpy.data.objects if o.type == "ARMATURE"]
        assert back["ude_licence"] == "CC BY-NC 4.0" and back["ude_model"] == "stand-in", path.name
        assert back["ude_segment_2"].startswith("text: a person bows") and back["ude_provenance"] == record


def test_flat_values_from_a_record():
    doc = {"engine": {"version": "0.2"}, "model": {"name": "m", "version": "sha256:ab", "licence": "CC0"},
           "options": {"seed": 2 ** 40, "decoder": "dmd", "steps": None}, "resolved": {"steps": 20}, "take": 0,
           "segments": [{"kind": "audio", "file": "song.wav", "start": 10.0, "end": 30.5, "seconds": 20.5,
                         "seed": 7}, "not a table"]}
    flat = provenance.flat(doc)
    assert flat["ude_seed"] == str(2 ** 40)  # beyond a 32-bit custom property: kept as text
    assert flat["ude_steps"] == 20 and flat["ude_segments"] == 2 and "ude_segment_2" not in flat
    assert flat["ude_segment_1"] == "audio: song.wav 10-30.5 s (20.5 s, seed 7)"
    assert json.loads(flat["ude_provenance"]) == doc and set(flat) <= provenance.KEYS
