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

from .pure.engine import UDEError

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


def stash_action(obj: bpy.types.Object, action: bpy.types.Action, slot=None) -> None:
    """Put an action on a muted NLA track of its own, named as the action (kept, with a
    fake user), the way Blender's Stash does."""
    ad = obj.animation_data or obj.animation_data_create()
    action.use_fake_user = True
    track = ad.nla_tracks.new()
    track.name = STASH_TRACK
    start = int(np.floor(action.frame_range[0]))
    strip = track.strips.new(action.name, start, action)
    _set_strip_slot(strip, slot if slot is not None else object_slot(action))
    track.mute = True


def stash(obj: bpy.types.Object) -> bpy.types.Action | None:
    """Move the object's active action onto a muted NLA track (kept, with a fake user)."""
    ad = obj.animation_data
    if ad is None or ad.action is None:
        return None
    prev = ad.action
    stash_action(obj, prev, ad.action_slot if SLOTTED else None)
    ad.action = None
    return prev


def on_nla(obj: bpy.types.Object, action: bpy.types.Action) -> bool:
    """Whether one of the object's NLA strips holds the action (so it is kept there)."""
    ad = obj.animation_data
    return ad is not None and any(s.action == action for t in ad.nla_tracks for s in t.strips)


def unstash(obj: bpy.types.Object, action: bpy.types.Action) -> None:
    """Take the action's strips off the object's NLA; tracks left empty go too."""
    ad = obj.animation_data
    if ad is None:
        return
    for track in list(ad.nla_tracks):
        for strip in [s for s in track.strips if s.action == action]:
            track.strips.remove(strip)
        if len(track.strips) == 0:
            ad.nla_tracks.remove(track)


def object_slot(action: bpy.types.Action):
    """The action's first slot for objects (None on Blender without slots)."""
    if not SLOTTED:
        return None
    return next((s for s in action.slots if s.target_id_type == "OBJECT"), None)


def use_action(obj: bpy.types.Object, action: bpy.types.Action, slot=None) -> None:
    """Make `action` the object's active one. The action it replaces is stashed unless the
    NLA holds it already (a take seen before), so nothing is lost and nothing doubles."""
    ad = obj.animation_data or obj.animation_data_create()
    if ad.action is not None and ad.action != action and not on_nla(obj, ad.action):
        stash(obj)
    ad.action = action
    if SLOTTED:
        slot = slot if slot is not None else object_slot(action)
        if slot is not None:
            ad.action_slot = slot


def assign(writer: ActionWriter) -> None:
    """Make the writer's action the object's active one, stashing any previous action."""
    use_action(writer.obj, writer.action, writer.slot)


def read_keys(fc) -> np.ndarray:
    """An F-curve's keys as (n, 2) frame, value."""
    co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    return co.reshape(-1, 2)


def _interpolations(fc) -> np.ndarray:
    out = np.empty(len(fc.keyframe_points), dtype=np.int32)
    fc.keyframe_points.foreach_get("interpolation", out)
    return out


def splice(new: bpy.types.Action, old: bpy.types.Action, boundary: float) -> None:
    """Every F-curve of `new` takes the keys of the same curve of `old` before the boundary
    frame, exactly (values and interpolation), and keeps its own from the boundary on."""
    old_curves = {(f.data_path, f.array_index): f for f in action_fcurves(old)}
    new_curves = action_fcurves(new)
    missing = [f.data_path for f in new_curves if (f.data_path, f.array_index) not in old_curves]
    if missing or len(new_curves) != len(old_curves):
        raise UDEError(f"the take's channels differ ({(missing or ['one of its curves'])[0]}): was the bone "
                       "mapping changed? Its earlier segments cannot be kept exactly")
    for fc in new_curves:
        was = old_curves[(fc.data_path, fc.array_index)]
        before, after = read_keys(was), read_keys(fc)
        keep_old, keep_new = before[:, 0] < boundary, after[:, 0] >= boundary
        co = np.concatenate([before[keep_old], after[keep_new]])
        kinds = np.concatenate([_interpolations(was)[keep_old], _interpolations(fc)[keep_new]])
        points = fc.keyframe_points
        points.clear()
        points.add(len(co))
        points.foreach_set("co", co.astype(np.float32).ravel())
        points.foreach_set("interpolation", kinds)
        fc.update()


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
