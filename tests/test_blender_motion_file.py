"""Any motion file onto any rig, in the bpy module: a BVH written by Blender's own BVH
exporter lands on a Mixamo-named rig, an .npz of `ude generate` lands as a generation
does, existing animation is stashed, and the headless batch does the same (--motion)."""

from __future__ import annotations

import numpy as np
import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

from ude_blender import batch, keys  # noqa: E402

from test_blender_support import add_text, addon, all_keys, fake, status  # noqa: E402,F401  (shared fixtures)


def exported_bvh(fake, path, seconds=2.0):
    """A Mixamo-named A-pose rig (no prefix) animated by a generation, written by Blender's
    own BVH exporter; returns the SMPL motion it was animated with."""
    scene = bpy.context.scene
    scene.render.fps = 20
    source = tb.mixamo_apose(prefix="", name="Source")
    scene.ude.target = source
    add_text(scene, "a person walks", seconds)
    assert bpy.ops.ude.generate() == {"FINISHED"}
    bpy.context.view_layer.objects.active = source
    source.select_set(True)
    assert bpy.ops.export_anim.bvh(filepath=str(path), frame_start=scene.frame_start,
                                   frame_end=scene.frame_end) == {"FINISHED"}
    motion = fake.generate(*fake.calls[-1])[0]
    scene.ude.segments.clear()
    return motion


def test_a_bvh_from_blenders_exporter_lands_on_a_mixamo_rig(fake, tmp_path):
    scene = bpy.context.scene
    motion = exported_bvh(fake, tmp_path / "walk.bvh")
    rig = tb.mixamo_apose(prefix="mixamorig:", name="Hero", seed=11)
    rig.animation_data_create().action = mine = bpy.data.actions.new("hero idle")
    scene.ude.target, scene.ude.cleanup = rig, False
    assert bpy.ops.ude.apply_motion_file(filepath=str(tmp_path / "walk.bvh")) == {"FINISHED"}, status().error
    action = rig.animation_data.action
    assert action.name == "UDE walk.bvh" and keys.on_nla(rig, mine)  # the idle is stashed, not overwritten
    assert len(rig.ude_takes.items) == 0  # a file is no take of a generation
    assert action["ude_source"] == str(tmp_path / "walk.bvh") and "ude_provenance" in rig
    frames = np.arange(1, 41)
    assert (scene.frame_start, scene.frame_end) == (1, 40)
    # Every limb of the rig points where the walk's does (the file starts facing forward
    # from the origin, as generated motion does: compare with the walk turned the same way).
    bones = {j: "mixamorig:" + b for j, b in tb.MIXAMO.items()}
    err = tb.limb_errors(rig, bones, motion.canonicalize(), frames, (frames - 1) / 20.0)
    assert err.max() < 1.0, err.max()


def test_plant_feet_on_a_file_without_contacts(fake, tmp_path):
    scene = bpy.context.scene
    exported_bvh(fake, tmp_path / "walk.bvh")
    rig = tb.mixamo_apose(prefix="mixamorig:", name="Hero")
    scene.ude.target = rig
    assert bpy.ops.ude.apply_motion_file(filepath=str(tmp_path / "walk.bvh")) == {"FINISHED"}, status().error
    paths = {f.data_path for f in keys.action_fcurves(rig.animation_data.action)}
    assert '["ude_contact_left_heel"]' in paths  # contacts found, keyed, and the feet planted on them


def test_an_npz_lands_as_the_generation_did(fake, tmp_path):
    scene = bpy.context.scene
    scene.render.fps = 24
    scene.ude.cleanup = False
    first = tb.mixamo_apose(name="First")
    scene.ude.target = first
    add_text(scene, "a person waves", 1.5)
    bpy.ops.ude.generate()
    motion = fake.generate(*fake.calls[-1])[0]
    motion.save(tmp_path / "wave.npz")
    second = tb.mixamo_apose(name="Second")
    scene.ude.target = second
    assert bpy.ops.ude.apply_motion_file(filepath=str(tmp_path / "wave.npz")) == {"FINISHED"}, status().error
    want, got = all_keys(first.animation_data.action), all_keys(second.animation_data.action)
    assert set(want) == set(got)
    assert all(np.allclose(want[c], got[c], atol=1e-5) for c in want)
    action = second.animation_data.action
    assert action["ude_model"] == "stand-in" and action["ude_source"].endswith("wave.npz")  # its own record


@pytest.mark.parametrize("name,match", [("walk.txt", "unknown motion format"), ("missing.bvh", "no such file"),
                                         ("broken.bvh", "broken.bvh"), ("", "choose a motion file")])
def test_bad_files_get_one_line(fake, tmp_path, name, match):
    (tmp_path / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    (tmp_path / "walk.txt").write_text("hello")
    with pytest.raises(RuntimeError, match=match):
        bpy.ops.ude.apply_motion_file(filepath=str(tmp_path / name) if name else "")
    assert status().error and "\n" not in status().error and not bpy.data.actions


def test_batch_motion_onto_a_rig_from_a_blend(fake, tmp_path, capsys):
    exported_bvh(fake, tmp_path / "walk.bvh", seconds=1.0)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    tb.mixamo_apose(name="Hero")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "rig.blend"))
    calls = len(fake.calls)
    out = tmp_path / "hero.blend"
    assert batch.main(["--motion", str(tmp_path / "walk.bvh"), "--rig", f"{tmp_path / 'rig.blend'}:Hero",
                       "--fps", "20", "--out", str(out)]) == 0, capsys.readouterr().err
    assert len(fake.calls) == calls  # nothing generated
    bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
    hero = bpy.data.objects["Hero"]
    fc = keys.action_fcurves(hero.animation_data.action)[0]
    assert (fc.keyframe_points[0].co[0], fc.keyframe_points[-1].co[0]) == (1, 20)
    assert batch.main(["--motion", str(tmp_path / "walk.bvh"), "--text", "x", "--out", str(out)]) == 2
    assert "either --motion or" in capsys.readouterr().err
    assert batch.main(["--motion", str(tmp_path / "nope.npz"), "--out", str(out)]) == 2
    assert "file not found" in capsys.readouterr().err


def test_batch_refuses_a_regenerating_job_with_a_pointer(fake, tmp_path, capsys):
    (tmp_path / "j.toml").write_text('[[jobs]]\nout = "b.blend"\nfrom = "a.npz"\nregenerate = 2\n')
    assert batch.main(["--job", str(tmp_path / "j.toml")]) == 2
    assert "put the motion it writes onto a rig with --motion" in capsys.readouterr().err


def test_refused_while_a_generation_runs(fake, monkeypatch, tmp_path):
    """The running generation will write onto the rig: a file applied now would race it."""
    from ude_blender import ops

    scene = bpy.context.scene
    add_text(scene, "a person walks", 1.0)
    tb.use_fake_pipeline(monkeypatch, delay=0.5)
    assert bpy.ops.ude.generate(threaded=True) == {"FINISHED"}
    assert ops.SESSION.busy()
    with pytest.raises(RuntimeError, match="a generation is running"):
        bpy.ops.ude.apply_motion_file(filepath=str(tmp_path / "any.bvh"))
    tb.run_timer(ops._drain)
    assert not status().running and not status().error, status().error
