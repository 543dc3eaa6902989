"""Put generated motions into a scene: the main-thread half of Generate (and of the batch).

A Request is everything Generate needs, gathered and checked on the main thread when the
button is pressed (so bad input fails at once, before any work starts); `apply` runs on
the main thread when the motions come back. It looks the target up again by its session
id (renaming is fine, deleting is an error), creates the SMPL armature when there is no
target, and writes one new action per variation. If anything fails half way, what it
created is removed again: the scene is left as it was.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import bpy
import numpy as np

from . import blender_rig, keys
from .pure import mapping as mp, provenance, rig_retarget as retarget, takes, timeline
from .pure.engine import MODEL_FPS, Options, Segment, UDEError
from .sequencer import fps_of


@dataclass
class Request:
    scene: str
    segments: tuple[Segment, ...]
    anchors: tuple[float | None, ...]  # scene frame each segment must start at, or None
    labels: tuple[str, ...]  # per segment, for NLA strips and the action's name
    options: Options = field(default_factory=Options)
    target_uid: int | None = None  # session_uid of the armature; None: create the SMPL one
    target_name: str = ""
    mapping: mp.Mapping | None = None
    model_dir: str = ""
    start_frame: float = 1.0
    in_place: bool = False
    scale_root: bool = True
    nla: bool = False
    frame_range: bool = True
    body: str = "STAND_IN"
    smpl_model: str = ""
    take_number: int = 1  # the first new action is take vN (More Takes continues the count)
    keep_before: tuple[int, int] | None = None  # (session_uid of a take's action, segment): Regenerate
    source: str = ""  # a motion file applied instead of generated motion (its path)
    take_seed: int | None = None  # the seed the take list shows (None: options.seed)
    take_index: int = 0  # which of the options' samples the first motion is (Regenerate: the take's)

    def stored(self) -> takes.StoredRequest:
        return takes.StoredRequest(self.segments, self.options, self.anchors, self.labels, self.start_frame,
                                   self.in_place, self.scale_root, self.nla, self.frame_range)


@dataclass
class Result:
    object: str
    actions: list[str]
    first: int
    last: int
    keys: int
    seconds: float  # time spent writing keys
    warnings: list[str] = field(default_factory=list)
    placement: timeline.Placement | None = None
    mapping: mp.Mapping | None = None
    created: bool = False


def find_object(uid: int | None, name: str):
    if uid is not None:
        for obj in bpy.data.objects:
            if obj.session_uid == uid:
                return obj
        raise UDEError(f"the target armature {name!r} was deleted while generating")
    return None


def bundled_presets(user_dir: str | None = None) -> list[mp.Preset]:
    return mp.load_presets(mp.bundled_dir(), user_dir)


def smpl_mapping(bone_names) -> mp.Mapping:
    preset = next(p for p in bundled_presets() if p.key == "smpl")
    return mp.resolve(preset, bone_names)


def check_mapping(obj, m: mp.Mapping) -> None:
    names = set(obj.data.bones.keys())
    missing = [b for b in list(m.bones.values()) + list(m.geometry.values()) + [m.root] if b and b not in names]
    if missing:
        raise UDEError(f"armature {obj.name!r} has no bone {missing[0]!r} (renamed or deleted?); "
                       "detect the mapping again")


def prepare(obj, m: mp.Mapping, view_layer=None) -> retarget.Plan:
    """The retargeting plan for an armature, measuring constraint-driven controls if any."""
    check_mapping(obj, m)
    rig = blender_rig.rig_from_object(obj)
    follows = None
    if blender_rig.has_constraints(obj, m.bones):
        follows = blender_rig.probe_follows(obj, rig, m.bones, m.root, m.properties, view_layer)
    return retarget.plan(rig, m.bones, m.root or None, m.geometry, follows=follows)


def write_motion(obj, p: retarget.Plan, motion, frames: np.ndarray, times: np.ndarray, name: str,
                 in_place: bool = False, properties=None, plant: bool = False) -> tuple[keys.ActionWriter, int]:
    """A new action with the motion on `obj`. plant: lock the feet on this rig's own
    proportions too (needs root motion scaled to the rig, not in place). The motion's
    contacts, when it has them, are keyed as ude_contact_* properties of the object."""
    trans, poses = motion.sample_at(times)
    contacts = None
    if motion.contacts is not None:
        contacts = retarget.module_contacts().resample_contacts(motion.contacts, motion.fps, times)
    if plant and not in_place and motion.contacts is not None and len(times) > 1:
        fps = 1.0 / float(np.median(np.diff(times)))
        poses, trans = retarget.plant_on_rig(p, poses, trans, fps, contacts)
    solution = retarget.solve(p, poses, trans, in_place=in_place)
    channels = retarget.channels(p, solution, properties)
    writer = keys.ActionWriter(obj, name)
    n = writer.write(channels, frames)
    if contacts is not None:
        for ch in retarget.contact_channels(contacts):
            if ch.prop not in obj.keys():
                obj[ch.prop] = False
                obj.id_properties_ui(ch.prop).update(description="UDE foot contact (1: planted); "
                                                                 "keyed per frame, edit freely")
        n += writer.write(retarget.contact_channels(contacts), frames, interpolation="CONSTANT")
    return writer, n


def _action_name(labels) -> str:
    first = next((lab for lab in labels if lab), "motion")
    return f"UDE {first}"[:60]


def apply(request: Request, motions, context=None) -> Result:
    context = context or bpy.context
    scene = bpy.data.scenes.get(request.scene)
    if scene is None:
        raise UDEError(f"scene {request.scene!r} was deleted while generating")
    if not motions:
        raise UDEError("the engine returned no motion")
    created_objects, created_actions, saved = [], [], None
    try:
        obj = find_object(request.target_uid, request.target_name)
        if obj is None:
            collection = scene.collection
            obj = blender_rig.create_smpl_armature(collection, body=request.body, smpl_model=request.smpl_model)
            created_objects += [obj] + list(obj.children)
            m = smpl_mapping(obj.data.bones.keys())
        else:
            if obj.type != "ARMATURE":
                raise UDEError(f"{obj.name!r} is no longer an armature")
            m = request.mapping or mp.detect(obj.data.bones.keys(), bundled_presets(), repr(obj.name))
            saved = _animation_state(obj)
        view_layer = context.view_layer if context.scene == scene else scene.view_layers[0]
        p = prepare(obj, m, view_layer)
        if not request.scale_root:
            p.scale = 1.0
        fps = fps_of(scene)
        placements, total_keys, spent = [], 0, 0.0
        writers = []
        base = _action_name(request.labels)
        source = _source_take(request)
        for i, motion in enumerate(motions):
            place = timeline.place_chain(motion.segments, motion.fps or MODEL_FPS, motion.num_frames, fps,
                                         list(request.anchors), request.start_frame)
            t0 = time.perf_counter()
            name = takes.take_name(base, request.take_number + i, len(motions) == 1)
            writer, n = write_motion(obj, p, motion, place.frames(), place.times(fps), name,
                                     request.in_place, m.properties,
                                     plant=request.options.cleanup and request.scale_root)
            created_actions.append(writer.action)
            if source is not None:  # Regenerate: the segments before it keep their keys exactly
                keys.splice(writer.action, source, takes.boundary_frame(place.segments, request.keep_before[1]))
            stamp(writer.action, motion, request, m, obj, request.take_number + i, i)
            spent += time.perf_counter() - t0
            total_keys += n
            writers.append(writer)
            placements.append(place)
        # Later variations are stashed first, so the first ends up active and every
        # earlier action of the object stays on the NLA.
        for writer in reversed(writers[1:]):
            keys.assign(writer)
            keys.stash(obj)
        keys.assign(writers[0])
        show_provenance(obj, writers[0].action)
        place = placements[0]
        if request.nla and place.segments:
            keys.segment_strips(writers[0], place.segments, request.labels)
        if request.frame_range:
            scene.frame_start, scene.frame_end = place.first, max(place.last, place.first)
        warnings = list(p.warnings) + list(place.warnings)
        return Result(obj.name, [w.action.name for w in writers], place.first, place.last, total_keys,
                      spent, warnings, place, m, bool(created_objects))
    except BaseException:
        if saved is not None:
            _restore_animation(*saved)
        _remove(created_objects, created_actions)
        raise


def _source_take(request: Request):
    if request.keep_before is None:
        return None
    uid = request.keep_before[0]
    action = next((a for a in bpy.data.actions if a.session_uid == uid), None)
    if action is None:
        raise UDEError("the take being regenerated was deleted meanwhile")
    return action


TOKENS, SEGMENT_FRAMES, REQUEST, SAMPLE = "ude_tokens", "ude_segment_frames", "ude_request", "ude_sample"


def stamp(action, motion, request: Request, m: mp.Mapping, obj, number: int, sample: int) -> None:
    """The action's provenance (custom properties) and what More Takes and Regenerate need:
    the request, the motion's tokens and its segments' frames."""
    sample += request.take_index
    addon = {"rig": obj.name, "mapping": m.preset, "take": number, "sample": sample,
             "samples": request.options.samples, "source": request.source}
    if request.keep_before is not None:
        addon["regenerated_segment"] = request.keep_before[1] + 1
    doc = provenance.record(motion.provenance, request.segments, request.options, addon)
    for key, value in provenance.flat(doc).items():
        action[key] = value
    if not request.source:  # a motion file is no request to make more of
        action[REQUEST] = takes.dump_request(request.stored())
        action[SAMPLE] = sample
    if motion.tokens is not None and len(motion.tokens):
        action[TOKENS] = [int(t) for t in np.asarray(motion.tokens).ravel()]
    if motion.segments is not None and len(motion.segments):
        action[SEGMENT_FRAMES] = [int(v) for v in np.asarray(motion.segments).ravel()]


def show_provenance(obj, action) -> None:
    """The object carries the provenance of the action it plays (FBX and glTF keep an
    object's custom properties, not an action's): copied from the action, flat keys only."""
    for key in [k for k in obj.keys() if k in provenance.KEYS]:
        del obj[key]
    for key in action.keys():
        if key in provenance.KEYS:
            obj[key] = action[key]


def _animation_state(obj):
    """What putting actions in place changes on an existing object: its active action
    (and slot) and its NLA tracks (stashing appends some)."""
    ad = obj.animation_data
    if ad is None:
        return obj, False, None, None, 0
    return obj, True, ad.action, ad.action_slot if keys.SLOTTED else None, len(ad.nla_tracks)


def _restore_animation(obj, had_data, action, slot, tracks):
    try:
        if not had_data:
            obj.animation_data_clear()
            return
        ad = obj.animation_data
        while ad is not None and len(ad.nla_tracks) > tracks:
            ad.nla_tracks.remove(ad.nla_tracks[len(ad.nla_tracks) - 1])
        ad.action = action
        if slot is not None:
            ad.action_slot = slot
    except (ReferenceError, RuntimeError, AttributeError):
        pass  # the object went away too: nothing of it to put back


def _remove(objects, actions):
    for action in actions:
        try:
            bpy.data.actions.remove(action)
        except (ReferenceError, RuntimeError):
            pass
    for obj in objects:
        try:
            data = obj.data
            bpy.data.objects.remove(obj)
            if data is not None and data.users == 0:
                if isinstance(data, bpy.types.Armature):
                    bpy.data.armatures.remove(data)
                elif isinstance(data, bpy.types.Mesh):
                    bpy.data.meshes.remove(data)
        except (ReferenceError, RuntimeError):
            pass
