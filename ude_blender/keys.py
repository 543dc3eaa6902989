"""Write retargeted channels into a new action, fast, and keep what was there before.

Keys go in with `keyframe_points.add` + `foreach_set` (no keyframe_insert loops). Blender
4.4 introduced slotted (layered) actions and 5.0 removed `Action.fcurves`, so where actions
have slots the curves live in layers[0].strips[0].channelbag(slot); 4.2/4.3 (the legacy
path, tested on bpy 4.2 by `make test-blender`) use action.fcurves.
Nothing is ever overwritten: each generation is a new action with a fake user, and the
action it replaces is stashed on the NLA, muted, the way Blender's own Stash does.
"""

from __future__ import annotations

import bpy
import numpy as np

# A feature check, not a version check: Action.slots exists from 4.4 (slotted actions).
SLOTTED = "slots" in bpy.types.Action.bl_rna.properties
STASH_TRACK = "[Action Stash]"
_INTERPOLATION = {"CONSTANT": 0, "LINEAR": 1, "BEZIER": 2}


class ActionWriter:
    """A fresh action for one object, and a way to add dense F-curves to it."""

    def __init__(self, obj: bpy.types.Object, name: str):
        self.obj = obj
        self.action = bpy.data.actions.new(name)
        self.action.use_fake_user = True
        self._groups: dict[str, object] = {}
        self.slot = None
        if SLOTTED:
            self.slot = self.action.slots.new(id_type="OBJECT", name=obj.name)
            layer = self.action.layers.new("Layer")
            strip = layer.strips.new(type="KEYFRAME")
            self._bag = strip.channelbag(self.slot, ensure=True)

    def _fcurve(self, data_path: str, index: int, group: str):
        if SLOTTED:
            fc = self._bag.fcurves.new(data_path, index=index)
            grp = self._groups.get(group)
            if grp is None:
                grp = self._groups[group] = self._bag.groups.new(group)
            fc.group = grp
            return fc
        return self.action.fcurves.new(data_path, index=index, action_group=group)

    def write(self, channels, frames: np.ndarray, interpolation: str = "LINEAR") -> int:
        """One F-curve per channel; a channel with one value is held at frames[0]. Returns keys written."""
        frames = np.asarray(frames, dtype=np.float32)
        total = 0
        for ch in channels:
            values = np.asarray(ch.values, dtype=np.float32).ravel()
            at = frames if len(values) == len(frames) else frames[:1]
            if len(values) != len(at):
                raise ValueError(f"{ch.data_path}: {len(values)} values for {len(frames)} frames")
            fc = self._fcurve(ch.data_path, ch.index, ch.bone)
            points = fc.keyframe_points
            points.add(len(values))
            co = np.empty(2 * len(values), dtype=np.float32)
            co[0::2], co[1::2] = at, values
            points.foreach_set("co", co)
            points.foreach_set("interpolation", np.full(len(values), _INTERPOLATION[interpolation], dtype=np.int32))
            fc.update()
            total += len(values)
        return total

    def fcurves(self):
        return self._bag.fcurves if SLOTTED else self.action.fcurves


def action_fcurves(action, slot=None):
    """An action's F-curves on any supported Blender (for reading back, e.g. in tests)."""
    if not SLOTTED or not getattr(action, "is_action_layered", False):
        return list(action.fcurves)
    out = []
    for layer in action.layers:
        for strip in layer.strips:
            for bag in strip.channelbags:
                if slot is None or bag.slot == slot:
                    out.extend(bag.fcurves)
    return out


def _set_strip_slot(strip, slot):
    if SLOTTED and slot is not None:
        try:
            strip.action_slot = slot
        except (AttributeError, TypeError, RuntimeError):
            pass


def stash(obj: bpy.types.Object) -> bpy.types.Action | None:
    """Move the object's active action onto a muted NLA track (kept, with a fake user)."""
    ad = obj.animation_data
    if ad is None or ad.action is None:
        return None
    prev = ad.action
    prev_slot = ad.action_slot if SLOTTED else None
    prev.use_fake_user = True
    track = ad.nla_tracks.new()
    track.name = STASH_TRACK
    start = int(np.floor(prev.frame_range[0]))
    strip = track.strips.new(prev.name, start, prev)
    _set_strip_slot(strip, prev_slot)
    track.mute = True
    ad.action = None
    return prev


def assign(writer: ActionWriter) -> None:
    """Make the writer's action the object's active one, stashing any previous action."""
    obj = writer.obj
    ad = obj.animation_data or obj.animation_data_create()
    if ad.action is not None and ad.action != writer.action:
        stash(obj)
    ad.action = writer.action
    if SLOTTED:
        ad.action_slot = writer.slot


def segment_strips(writer: ActionWriter, ranges, names, track_name: str = "UDE segments"):
    """One NLA strip per segment on a new track, all over the writer's one action.

    The action then is no longer the active one (it would play on top of its own strips);
    it stays alive through its fake user and the strips.
    """
    obj = writer.obj
    ad = obj.animation_data or obj.animation_data_create()
    if ad.action is not None:
        stash(obj)
    track = ad.nla_tracks.new()
    track.name = track_name
    strips = []
    for (f0, f1), name in zip(ranges, names):
        start, end = int(round(f0)), int(round(f1))
        if end <= start:
            continue
        strip = track.strips.new((name or "segment")[:60], start, writer.action)
        _set_strip_slot(strip, writer.slot)
        strip.action_frame_start = start
        strip.action_frame_end = end
        strip.frame_end_ui = end
        strips.append(strip)
    return track, strips
