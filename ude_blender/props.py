"""Settings: per scene (what to generate), per armature (its bone mapping and the takes of
its last generation), per window manager (progress and errors, never saved)."""

from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from .pure.rig_retarget import JOINTS


def _is_armature(self, obj):
    return obj.type == "ARMATURE"


class UDE_PG_segment(bpy.types.PropertyGroup):
    kind: EnumProperty(name="Kind", items=[("TEXT", "Text", "A text prompt", "FONT_DATA", 0),
                                           ("AUDIO", "Audio", "Music from a sound strip or a file", "SOUND", 1)])
    prompt: StringProperty(name="Prompt", description="What the character does",
                           default="a person walks forward")
    seconds: FloatProperty(name="Seconds", description="Length of this text segment",
                           default=4.0, min=0.2, max=600.0, step=20, precision=1)
    source: EnumProperty(name="Source", items=[("STRIP", "Sound Strip", "A sound strip of the sequencer: "
                                                "exactly the part it plays, where it plays"),
                                               ("FILE", "File", "A sound file, from Start to End seconds")])
    strip: StringProperty(name="Strip", description="Sound strip in the scene's sequencer")
    filepath: StringProperty(name="File", subtype="FILE_PATH")
    start: FloatProperty(name="Start", description="Seconds into the file", default=0.0, min=0.0)
    end: FloatProperty(name="End", description="Seconds into the file (0: to its end)", default=0.0, min=0.0)
    audio_prompt: StringProperty(name="Prompt", default="",
                                 description="Optional: steer the music's motion, e.g. 'walks to the beat' "
                                             "(for a model trained with music prompts; empty: the music alone)")


class UDE_PG_bone(bpy.types.PropertyGroup):
    # `name` (inherited) holds the SMPL joint; `bone` the rig's bone playing it.
    bone: StringProperty(name="Bone", description="The rig's bone for this SMPL joint (empty: not driven)")


class UDE_PG_rig(bpy.types.PropertyGroup):
    bones: CollectionProperty(type=UDE_PG_bone)
    root: StringProperty(name="Root Bone", description="Bone that carries root motion (empty: the Pelvis bone)")
    preset: StringProperty(name="Preset", description="Preset the mapping came from")
    active: IntProperty()
    # No methods here: in the bpy 4.2 module a PropertyGroup holding a CollectionProperty
    # and a Python method crashes the process at exit. rig_bones and fill_rig below.


def rig_bones(rig) -> dict[str, str]:
    """An armature's mapping table (obj.ude_rig) as {SMPL joint: bone}."""
    return {item.name: item.bone for item in rig.bones if item.bone}


def fill_rig(rig, bones: dict[str, str], root: str = "", preset: str = "") -> None:
    rig.bones.clear()
    for joint in JOINTS:
        item = rig.bones.add()
        item.name, item.bone = joint, bones.get(joint, "")
    rig.root, rig.preset = root, preset


class UDE_PG_take(bpy.types.PropertyGroup):
    # `name` (inherited) is what the list shows; the action is held by pointer, so renaming
    # the action in Blender keeps the take, and deleting it shows as an empty take.
    action: PointerProperty(name="Action", type=bpy.types.Action)
    seed: IntProperty(name="Seed", description="The seed this take was sampled with", min=0)


class UDE_PG_takes(bpy.types.PropertyGroup):
    """The takes of an armature's last generation (Object.ude_takes): saved with the
    armature, so the list is there when the .blend is opened again."""

    items: CollectionProperty(type=UDE_PG_take)
    active: IntProperty(name="Take")
    made: IntProperty(description="Takes made of this request so far (the next is v<made + 1>)")
    next_seed: IntProperty(description="A seed no take of this request has used", min=0)


def add_takes(takes, actions, seed: int, replace: bool) -> None:
    """Put new actions in an armature's take list (replace: they are the whole list now,
    takes of a new request). The first new one is the active row."""
    if replace:
        takes.items.clear()
        takes.made = takes.next_seed = 0
    for action in actions:
        item = takes.items.add()
        item.name, item.action, item.seed = action.name, action, seed
    takes.made += len(actions)
    takes.next_seed = max(takes.next_seed, seed + 1)
    takes.active = len(takes.items) - len(actions)


class UDE_PG_scene(bpy.types.PropertyGroup):
    target: PointerProperty(name="Armature", type=bpy.types.Object, poll=_is_armature,
                            description="Rig to animate (empty: create an SMPL armature)")
    segments: CollectionProperty(type=UDE_PG_segment)
    active_segment: IntProperty()
    seed: IntProperty(name="Seed", default=0, min=0)
    variations: IntProperty(name="Variations", description="How many motions to generate (one action each)",
                            default=1, min=1, max=16)
    decoder: EnumProperty(name="Decoder", items=[
        ("vq", "Fast", "The VQ decoder: fast and deterministic"),
        ("dmd", "Diffusion", "The diffusion decoder (DMD): slower, draws the motion's detail anew for each seed")])
    steps: IntProperty(name="Steps", description="Diffusion steps of the diffusion decoder",
                       default=20, min=1, max=1000)
    start: EnumProperty(name="Start", description="Where a chain without sound strips starts", items=[
        ("SCENE", "Scene Start", "At the scene's start frame"),
        ("CURRENT", "Current Frame", "At the current frame")])
    in_place: BoolProperty(name="In Place", description="Keep the character over its spot (no travel)")
    cleanup: BoolProperty(name="Plant Feet", default=True,
                          description="Lock feet in place while they touch the floor (leg IK, grounding), "
                                      "also on the target rig; contacts are keyed as ude_contact_* properties")
    beat_sync: BoolProperty(name="Beat Sync", default=True,
                            description="Music: the motion takes the music's tempo and its kinematic beats "
                                        "land on the music's beats")
    beat_accent: FloatProperty(name="Beat Accent", default=0.3, min=0.0, max=0.6, subtype="FACTOR",
                               description="With Beat Sync: how much the motion eases into each beat "
                                           "(0: not at all)")
    prompt_weight: FloatProperty(name="Prompt Weight", default=1.0, min=0.0, max=3.0,
                                 description="How strongly a music segment's prompt steers its motion "
                                             "(0: not at all, 1: as trained)")
    scale_root: BoolProperty(name="Scale Root Motion", default=True,
                             description="Scale root motion to the rig's leg length, so feet do not slide")
    nla: BoolProperty(name="NLA Strip per Segment",
                      description="Also lay the action out as one NLA strip per segment")
    frame_range: BoolProperty(name="Set Frame Range", default=True,
                              description="Set the scene's frame range to the generated motion")
    discard_takes: BoolProperty(name="Delete Others", default=True,
                                description="Keep: delete the other takes' actions (off: they stay stashed "
                                            "on the NLA, with their names)")
    body: EnumProperty(name="Body", description="Body of a newly created SMPL armature", items=[
        ("STAND_IN", "Stand-in", "A simple skinned figure"),
        ("SMPL", "SMPL Mesh", "The skinned SMPL mesh (needs your SMPL model file and smplx)"),
        ("NONE", "None", "Bones only")])


class UDE_PG_status(bpy.types.PropertyGroup):
    running: BoolProperty()
    stage: StringProperty()
    progress: FloatProperty(min=0.0, max=1.0)
    error: StringProperty()
    info: StringProperty()


classes = (UDE_PG_segment, UDE_PG_bone, UDE_PG_rig, UDE_PG_take, UDE_PG_takes, UDE_PG_scene, UDE_PG_status)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.ude = PointerProperty(type=UDE_PG_scene)
    bpy.types.Object.ude_rig = PointerProperty(type=UDE_PG_rig)
    bpy.types.Object.ude_takes = PointerProperty(type=UDE_PG_takes)
    bpy.types.WindowManager.ude_status = PointerProperty(type=UDE_PG_status)


def unregister():
    del bpy.types.WindowManager.ude_status
    del bpy.types.Object.ude_takes
    del bpy.types.Object.ude_rig
    del bpy.types.Scene.ude
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
