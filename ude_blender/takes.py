"""Takes: play, keep and add to the variations of the last generation; regenerate one segment.

The take list lives on the armature (Object.ude_takes, props.py): each take points at its
action. Use makes a take the active action (the one it replaces stays on the NLA), Keep
ends the choice (the others deleted, or left stashed on the NLA with their names), More
Takes samples new takes of the same request, and Regenerate Segment re-samples one
segment of the take in use and those after it, keeping the keys before it exactly. The
request comes from the take's own action (`ude_request`), so all of this works after the
.blend is reopened. More and Regenerate run in the worker thread, like Generate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import bpy
from bpy.props import BoolProperty, IntProperty

from . import apply as ap
from . import keys, ops, prefs
from .pure import takes as tk
from .pure.engine import UDEError


def target(context):
    obj = context.scene.ude.target
    if obj is None or obj.type != "ARMATURE":
        raise UDEError("no target armature: pick one (or Generate first)")
    return obj


def take_at(obj, index: int):
    items = obj.ude_takes.items
    if not 0 <= index < len(items):
        raise UDEError(f"{obj.name} has no take {index} (its list has {len(items)})")
    item = items[index]
    if item.action is None:
        raise UDEError(f"take {index} ({item.name}): its action was deleted")
    return item


def use(obj, index: int, scene=None):
    """Take `index` becomes the object's active action; returns the action."""
    action = take_at(obj, index).action
    keys.use_action(obj, action)
    obj.ude_takes.active = index
    ap.show_provenance(obj, action)
    if scene is not None and action.get(ap.REQUEST):
        if tk.load_request(action[ap.REQUEST], action.name).frame_range:
            first, last = action.frame_range
            scene.frame_start, scene.frame_end = int(round(first)), max(int(round(last)), int(round(first)))
    return action


def keep(obj, index: int, discard_others: bool, scene=None):
    """Keep take `index` (it plays); the others are deleted or stay stashed on the NLA."""
    action = use(obj, index, scene)
    for item in obj.ude_takes.items:
        other = item.action
        if other is None or other == action:
            continue
        if discard_others:
            keys.unstash(obj, other)
            bpy.data.actions.remove(other)
        elif not keys.on_nla(obj, other):
            keys.stash_action(obj, other)
    items = obj.ude_takes.items
    for i in reversed(range(len(items))):
        if items[i].action != action:
            items.remove(i)
    obj.ude_takes.active = 0
    return action


def stored_request(action) -> tk.StoredRequest:
    if not action.get(ap.REQUEST):
        raise UDEError(f"{action.name}: it carries no request (made by an older add-on?)")
    return tk.load_request(action[ap.REQUEST], action.name)


def request_for(context, obj, stored: tk.StoredRequest, options, **kw) -> ap.Request:
    return ap.Request(scene=context.scene.name, segments=stored.segments, anchors=stored.anchors,
                      labels=stored.labels, options=options, target_uid=obj.session_uid, target_name=obj.name,
                      mapping=ops.target_mapping(obj), model_dir=prefs.model_dir(context),
                      start_frame=stored.start_frame, in_place=stored.in_place,
                      scale_root=stored.scale_root, nla=False, frame_range=stored.frame_range, **kw)


def _number(obj) -> int:
    """The next take's number: one above every take made of this request (kept or not)."""
    return obj.ude_takes.made + 1


def more_request(context, obj, count: int) -> ap.Request:
    items = [it for it in obj.ude_takes.items if it.action is not None]
    if not items:
        raise UDEError(f"{obj.name} has no takes: Generate first")
    stored = stored_request(items[0].action)
    seed = obj.ude_takes.next_seed
    return request_for(context, obj, stored, tk.with_seed(stored.options, seed, count), take_number=_number(obj))


@dataclass(frozen=True)
class Redo:
    """What the engine's regenerate needs besides the new request: the take it starts from."""

    tokens: tuple[int, ...]
    previous: tuple  # the take's own segments
    index: int
    seed: int
    take: int  # which of its generation's samples the take was (the diffusion decoder's seed)


def regenerate_request(context, obj, index: int, seed: int) -> tuple[ap.Request, Redo]:
    """The request that regenerates segment `index` of the take in use (the list's active
    row), and what the engine needs of that take."""
    item = take_at(obj, obj.ude_takes.active)
    stored = stored_request(item.action)
    if not item.action.get(ap.TOKENS):
        raise UDEError(f"{item.action.name}: it carries no motion tokens to continue from")
    chain = (stored.segments, stored.anchors, stored.labels)
    if len(context.scene.ude.segments):  # the panel's segment from `index` on: an edited prompt or range
        panel = ops.build_request(context)
        chain = tk.regenerate_chain(stored, (panel.segments, panel.anchors, panel.labels), index)
    elif not 0 <= index < len(stored.segments):
        raise UDEError(f"segment {index + 1}: the take has {len(stored.segments)} segment(s)")
    seed = seed if seed >= 0 else obj.ude_takes.next_seed
    take = int(item.action.get(ap.SAMPLE, 0))
    redo = Redo(tuple(int(t) for t in item.action[ap.TOKENS]), stored.segments, index, seed, take)
    new = replace(stored, segments=tk.seeded(chain[0], index, seed), anchors=chain[1], labels=chain[2])
    request = request_for(context, obj, new, stored.options, take_number=_number(obj),
                          keep_before=(item.action.session_uid, index), take_seed=seed, take_index=take)
    return request, redo


def regenerate_work(request: ap.Request, redo: Redo):
    """The engine's half of Regenerate Segment, for the worker thread (or run_sync)."""
    segments, options = list(request.segments), request.options

    def run(pipe, progress, cancelled):
        return [pipe.regenerate(list(redo.tokens), segments, redo.index, options, seed=redo.seed,
                                progress=progress, cancel=cancelled, previous_segments=list(redo.previous),
                                take=redo.take)]

    return ops.make_work(request, run)


# --- operators -------------------------------------------------------------------------

class UDE_OT_take_use(bpy.types.Operator):
    bl_idname = "ude.take_use"
    bl_label = "Play Take"
    bl_description = "Make this take the armature's active action (the one it replaces stays on the NLA)"
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Take", min=0)

    def execute(self, context):
        try:
            action = use(target(context), self.index, context.scene)
        except UDEError as e:
            return ops.fail(self, context, e)
        self.report({"INFO"}, f"playing {action.name}")
        return {"FINISHED"}


class UDE_OT_take_keep(bpy.types.Operator):
    bl_idname = "ude.take_keep"
    bl_label = "Keep Take"
    bl_description = "Keep this take and end the choice: the others are deleted, or stay stashed on the NLA"
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Take", min=0)
    discard_others: BoolProperty(name="Delete Others", default=True,
                                 description="Delete the other takes' actions (off: stash them on the NLA)")

    def execute(self, context):
        try:
            action = keep(target(context), self.index, self.discard_others, context.scene)
        except UDEError as e:
            return ops.fail(self, context, e)
        self.report({"INFO"}, f"kept {action.name}")
        return {"FINISHED"}


class UDE_OT_take_more(ops.EngineOperator, bpy.types.Operator):
    bl_idname = "ude.take_more"
    bl_label = "More Takes"
    bl_description = "Generate more takes of the same request, with new seeds (in the background)"
    bl_options = {"REGISTER", "UNDO"}

    count: IntProperty(name="Takes", default=1, min=1, max=16)

    def prepare(self, context):
        request = more_request(context, target(context), self.count)
        return request, ops.make_work(request)


class UDE_OT_segment_regenerate(ops.EngineOperator, bpy.types.Operator):
    bl_idname = "ude.segment_regenerate"
    bl_label = "Regenerate Segment"
    bl_description = ("Re-sample one segment of the take in use (a new seed, or its edited prompt or strip "
                      "range) and those after it; the segments before it keep their keys exactly. A new take")
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Segment", min=0, description="The segment to regenerate (0: the first)")
    seed: IntProperty(name="Seed", default=-1, min=-1, description="Its new seed (-1: one no take has used)")

    def prepare(self, context):
        request, redo = regenerate_request(context, target(context), self.index, self.seed)
        return request, regenerate_work(request, redo)


classes = (UDE_OT_take_use, UDE_OT_take_keep, UDE_OT_take_more, UDE_OT_segment_regenerate)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
