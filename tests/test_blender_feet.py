"""Planted feet on the user's rig: after retargeting onto rigs of other proportions (SMPL,
Mixamo-named in an A-pose with longer limbs, Rigify's metarig, a generated Rigify rig) the
feet that the motion's contacts plant do not slide, and the contacts are keyed on the
armature object as ude_contact_* properties the animator can see and edit."""

from __future__ import annotations

import numpy as np
import pytest

import test_blender_support as tb
from test_contacts import walk_motion

bpy = pytest.importorskip("bpy")

import ude_blender  # noqa: E402
from ude_blender import apply as ap
from ude_blender import keys, ops
from ude_blender.pure import mapping as mp, timeline
from ude_core.post.cleanup import clean_motion  # noqa: E402
from ude_core.motion.contacts import CONTACT_NAMES  # noqa: E402
from ude_core.inference.job import Options  # noqa: E402

FPS = 24
HOLD = 1e-3  # metres: a planted foot moves less than this over its contact span


class WalkPipeline(tb.FakePipeline):
    """The engine's contract, with a sliding walk that the engine's clean-up has planted."""

    def generate(self, segments, options, progress=None, cancel=None):
        self.calls.append((list(segments), options))
        raw, _ = walk_motion(20.0, seconds=2.4, slide=0.1)
        m = clean_motion(raw) if options.cleanup else raw
        m.segments = np.array([[0, m.num_frames, 0]])
        m.texts = [s.prompt for s in segments]
        return [m]


@pytest.fixture()
def walk(monkeypatch):
    from ude_blender.pure import engine

    bpy.ops.wm.read_factory_settings(use_empty=True)
    ude_blender.register()
    fake = WalkPipeline()
    engine.forget_pipelines()
    monkeypatch.setattr(engine, "load_pipeline", lambda model_dir=None: fake)
    yield fake
    ude_blender.unregister()


def generate(target, cleanup=True):
    scene = bpy.context.scene
    scene.render.fps = FPS
    scene.ude.segments.clear()
    item = scene.ude.segments.add()
    item.kind, item.prompt, item.seconds = "TEXT", "a person walks", 2.4
    scene.ude.target = target
    scene.ude.cleanup = cleanup
    assert bpy.ops.ude.generate() == {"FINISHED"}
    return bpy.context.scene.ude.target or bpy.context.view_layer.objects.active


def keyed_contacts(obj, frames) -> np.ndarray:
    """(F, 4) the ude_contact_* channels of the object's action, read back from Blender."""
    curves = {fc.data_path: fc for fc in keys.action_fcurves(obj.animation_data.action)}
    out = np.zeros((len(frames), 4), dtype=bool)
    for k, name in enumerate(CONTACT_NAMES):
        fc = curves[f'["ude_contact_{name}"]']
        assert all(p.interpolation == "CONSTANT" for p in fc.keyframe_points)
        out[:, k] = [fc.evaluate(f) > 0.5 for f in frames]
    return out


def foot_spread(obj, bones: dict[str, str], frames, contacts) -> float:
    """Largest world-space movement of a heel or toe bone head within one contact span."""
    scene = bpy.context.scene
    names = [bones[j] for j in ("L_Ankle", "L_Foot", "R_Ankle", "R_Foot")]
    pos = np.zeros((len(frames), 4, 3))
    for i, f in enumerate(frames):
        scene.frame_set(int(f))
        pos[i] = [np.array(obj.matrix_world @ obj.pose.bones[n].head) for n in names]
    worst = 0.0
    from ude_core.motion.contacts import spans

    for k in range(4):
        for s, e in spans(contacts[:, k]):
            worst = max(worst, float(np.ptp(pos[s:e, k], axis=0).max()))
    return worst


def frames_of(obj):
    a = obj.animation_data.action
    return np.arange(int(a.frame_range[0]), int(a.frame_range[1]) + 1)


def check_planted(obj, bones, with_plant_off=True):
    frames = frames_of(obj)
    contacts = keyed_contacts(obj, frames)
    assert contacts.any(axis=0).all() and contacts.mean() > 0.3
    spread = foot_spread(obj, bones, frames, contacts)
    return spread, frames, contacts


def test_smpl_rig_feet_stay_planted_and_contacts_are_keyed(walk):
    obj = generate(None)
    assert obj.type == "ARMATURE" and "ude_contact_left_heel" in obj.keys()
    m = ap.smpl_mapping(obj.data.bones.keys())
    spread, frames, contacts = check_planted(obj, m.bones)
    print(f"\nSMPL rig: planted feet move at most {spread * 1000:.2f} mm")
    assert spread < HOLD


def test_mixamo_rig_of_other_proportions_keeps_feet_planted(walk):
    rig = tb.mixamo_apose()
    generate(rig)
    m = ops.target_mapping(rig)
    spread, frames, contacts = check_planted(rig, m.bones)
    # the same motion without planting on the rig: its longer, splayed legs slide
    p = ap.prepare(rig, m)
    motion = walk.generate(*walk.calls[-1])[0]
    place = timeline.place_chain(motion.segments, 20, motion.num_frames, FPS, [None], bpy.context.scene.frame_start)
    writer, _ = ap.write_motion(rig, p, motion, place.frames(), place.times(FPS), "unplanted", plant=False)
    keys.assign(writer)
    unplanted = foot_spread(rig, m.bones, frames, contacts)
    print(f"\nMixamo rig: planted feet move {spread * 1000:.2f} mm (without planting on the rig "
          f"{unplanted * 1000:.1f} mm)")
    assert spread < HOLD
    assert unplanted > 5 * HOLD


def test_rigify_metarig_keeps_feet_planted(walk):
    bpy.ops.preferences.addon_enable(module="rigify")
    bpy.ops.object.armature_human_metarig_add()
    meta = bpy.context.object
    generate(meta)
    m = ops.target_mapping(meta)
    spread, _, _ = check_planted(meta, m.bones)
    print(f"\nRigify metarig: planted feet move at most {spread * 1000:.2f} mm")
    assert spread < HOLD


def test_generated_rigify_deform_feet_stay_planted(walk):
    bpy.ops.preferences.addon_enable(module="rigify")
    bpy.ops.object.armature_human_metarig_add()
    bpy.ops.pose.rigify_generate()
    rig = bpy.data.objects["rig"]
    generate(rig)
    deform = mp.resolve(next(x for x in mp.load_presets(mp.bundled_dir()) if x.key == "rigify_deform"),
                        rig.data.bones.keys())
    spread, _, _ = check_planted(rig, deform.bones)
    print(f"\ngenerated Rigify (DEF bones): planted feet move at most {spread * 1000:.2f} mm")
    assert spread < 3 * HOLD


def test_switch_off_keys_no_contacts_and_keeps_existing_animation(walk):
    rig = tb.mixamo_apose()
    generate(rig)
    first = rig.animation_data.action
    generate(rig, cleanup=False)
    second = rig.animation_data.action
    assert second != first and first.name in bpy.data.actions  # the earlier take is kept (stashed)
    paths = {fc.data_path for fc in keys.action_fcurves(second)}
    assert not any("ude_contact_" in p for p in paths)
    assert walk.calls[-1][1].cleanup is False


def test_beat_sync_switch_reaches_the_engine(walk):
    rig = tb.mixamo_apose()
    generate(rig)
    assert walk.calls[-1][1].beat_sync is True
    assert walk.calls[-1][1].beat_accent == pytest.approx(Options().beat_accent)  # the panel's default is the engine's
    bpy.context.scene.ude.beat_sync = False
    bpy.context.scene.ude.beat_accent = 0.5
    generate(rig)
    assert walk.calls[-1][1].beat_sync is False and walk.calls[-1][1].beat_accent == pytest.approx(0.5)
