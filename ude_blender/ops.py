"""Operators: Generate and Cancel, the segment list, the bone mapping and its presets.

Generate gathers and checks a Request on the main thread, then runs the engine in a
worker thread (worker.Task); a bpy.app.timers callback drains the task's queue, shows its
progress, and applies the result on the main thread. In background mode (the bpy module,
`blender -b`) timers never fire, so the same operator runs the engine synchronously,
unless asked for the thread (`threaded=True`: the tests then run the timer as Blender's
event loop would, tests/test_blender_session.py).
"""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass, field, replace

import bpy
from bpy.app.handlers import persistent
from bpy.props import BoolProperty, EnumProperty, StringProperty

from . import apply as ap
from .pure import engine, mapping as mp, worker
from . import prefs, props, sequencer
from .pure.engine import Options, Segment, UDEError
from .pure.worker import Task, one_line, run_sync

POLL_SECONDS = 0.1


# --- gathering a request on the main thread ----------------------------------------------

def presets() -> list[mp.Preset]:
    problems: list[str] = []
    found = mp.load_presets(mp.bundled_dir(), prefs.user_dir("rig_presets", create=False), problems=problems)
    for line in problems:  # skipped, not fatal: one bad file must not hide the others
        print(f"UDE: skipped mapping preset: {line}")
    return found


def mapping_from_table(obj, all_presets=None) -> mp.Mapping | None:
    """The armature's own mapping table as a Mapping (None when the table is empty)."""
    rig = obj.ude_rig
    bones = props.rig_bones(rig)
    if not bones:
        return None
    source = next((p for p in (all_presets or presets()) if p.key == rig.preset), None)
    extra = mp.resolve(source, obj.data.bones.keys()) if source else mp.Mapping("", {})
    geometry = {j: b for j, b in extra.geometry.items() if bones.get(j) == extra.bones.get(j)}
    return mp.Mapping(rig.preset, bones, rig.root, geometry, extra.properties)


def target_mapping(obj) -> mp.Mapping:
    all_presets = presets()
    return mapping_from_table(obj, all_presets) or mp.detect(obj.data.bones.keys(), all_presets, repr(obj.name))


def segment_from_item(item, index: int, seq_scene) -> tuple[Segment, float | None, str]:
    where = f"segment {index + 1}"
    if item.kind == "TEXT":
        seg = Segment("text", prompt=item.prompt.strip(), seconds=float(item.seconds))
        return seg.validate(where), None, item.prompt.strip()
    if item.source == "STRIP":
        if not item.strip:
            raise UDEError(f"{where}: choose a sound strip")
        seg, frame = sequencer.strip_segment(seq_scene, item.strip)
        return replace(seg, prompt=item.audio_prompt.strip()).validate(where), frame, item.strip
    if not item.filepath:
        raise UDEError(f"{where}: choose a sound file")
    path = bpy.path.abspath(item.filepath)
    if item.filepath.startswith("//") and not bpy.data.filepath or path.startswith("//"):
        raise UDEError(f"{where}: {item.filepath} is relative to the .blend file, which is not saved yet")
    if not os.path.isfile(path):
        raise UDEError(f"{where}: file {path} not found")
    seg = Segment("audio", prompt=item.audio_prompt.strip(), path=os.path.normpath(path),
                  start=float(item.start) or None, end=float(item.end) or None)
    return seg.validate(where), None, os.path.basename(path)


def build_request(context) -> ap.Request:
    scene = context.scene
    s = scene.ude
    if len(s.segments) == 0:
        raise UDEError("add a text or audio segment first")
    seq_scene = getattr(context, "sequencer_scene", None) or scene
    segments, anchors, labels = [], [], []
    for i, item in enumerate(s.segments):
        seg, anchor, label = segment_from_item(item, i, seq_scene)
        segments.append(seg)
        anchors.append(anchor)
        labels.append(label)
    options = Options(seed=s.seed, samples=s.variations, decoder=s.decoder, steps=s.steps,
                      cleanup=s.cleanup, beat_sync=s.beat_sync, beat_accent=s.beat_accent,
                      prompt_weight=s.prompt_weight).validate()
    target, mapping = panel_target(context)
    if s.body == "SMPL" and target is None:
        from .pure import smpl_body

        smpl_body.find_model_file(prefs.smpl_model(context))
    return ap.Request(
        scene=scene.name, segments=tuple(segments), anchors=tuple(anchors), labels=tuple(labels),
        options=options, target_uid=target.session_uid if target else None,
        target_name=target.name if target else "", mapping=mapping, model_dir=prefs.model_dir(context),
        start_frame=float(scene.frame_start if s.start == "SCENE" else scene.frame_current),
        in_place=s.in_place, scale_root=s.scale_root, nla=s.nla, frame_range=s.frame_range, body=s.body,
        smpl_model=prefs.smpl_model(context))


def panel_target(context) -> tuple:
    """The panel's target armature and its mapping, checked now ((None, None): a new one)."""
    target = context.scene.ude.target
    if target is None:
        return None, None
    if target.type != "ARMATURE":
        raise UDEError(f"{target.name!r} is not an armature")
    mapping = target_mapping(target)
    ap.prepare(target, mapping, context.view_layer)  # fail now, not after generating
    return target, mapping


class Generated(list):
    """The engine's motions, with its warnings for the user (a prompt cut short)."""

    def __init__(self, motions, warnings=()):
        super().__init__(motions)
        self.warnings = list(warnings)


def make_work(request: ap.Request, run=None):
    """The engine's half of an operator, for a worker thread (or run_sync): load the model,
    then run(pipeline, progress, cancelled) -> motions (default: Generate's). Its warnings
    for the user travel back through the task's queue (worker.RELAY), not in the result."""
    segments, options, model_dir = list(request.segments), request.options, request.model_dir or None
    run = run or (lambda pipe, progress, cancel: pipe.generate(segments, options, progress=progress, cancel=cancel))

    def work(progress, cancelled):
        progress("loading model", 0.0)
        pipe = engine.pipeline(model_dir)
        with engine.keep_triton_out():
            return run(pipe, progress, cancelled)

    return work


# --- the running task -----------------------------------------------------------------

@dataclass
class Session:
    """The one generation in flight (module state: Blender has one UI to report to)."""

    task: Task | None = None
    request: ap.Request | None = None
    stopping: Task | None = None  # a cancelled task whose thread has not ended yet
    closed: bool = False  # the file was closed while generating: say so once it is loaded
    notes: list = field(default_factory=list)  # the running task's warnings, so far
    preload: Task | None = None  # the engine and model, loading since the panel first showed

    def busy(self) -> bool:
        return self.task is not None


SESSION = Session()


def preload(model_dir: str = "") -> Task:
    """Load the engine and the model off the main thread the first time the panel shows,
    so the first Generate does not wait seconds for it (engine.pipeline keeps it). A
    failure is left for Generate to report, with its own words, when the user asks."""
    if SESSION.preload is None:
        SESSION.preload = Task(lambda progress, cancelled: engine.pipeline(model_dir or None), "UDE preload").start()
    return SESSION.preload


def _status():
    return bpy.context.window_manager.ude_status


def _redraw():
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type in ("VIEW_3D", "SEQUENCE_EDITOR"):
                area.tag_redraw()


def _window_override():
    wm = bpy.context.window_manager
    window = bpy.context.window or (wm.windows[0] if wm.windows else None)
    if window is None:
        return {}
    return {"window": window, "screen": window.screen}


def report(message: str, kind: str = "ERROR") -> None:
    """Put a line on the status bar from outside an operator (timer callbacks)."""
    try:
        with bpy.context.temp_override(**_window_override()):
            bpy.ops.ude.report(message=message, kind=kind)
    except RuntimeError:
        pass  # an ERROR report also raises here; it has reached the status bar already
    print(f"UDE: {message}")


def finish(request: ap.Request, motions, status) -> ap.Result:
    result = ap.apply(request, motions)
    result.warnings[:0] = getattr(motions, "warnings", [])
    obj = bpy.data.objects.get(result.object)
    scene = bpy.data.scenes.get(request.scene)
    if obj is not None and result.mapping is not None and len(obj.ude_rig.bones) == 0:
        props.fill_rig(obj.ude_rig, result.mapping.bones, result.mapping.root, result.mapping.preset)
    if obj is not None and result.created and scene is not None:
        scene.ude.target = obj  # the next Generate animates the same figure (a new action)
    if obj is not None and not request.source:  # a motion file is no take of a generation
        actions = [bpy.data.actions[name] for name in result.actions]
        seed = request.options.seed if request.take_seed is None else request.take_seed
        props.add_takes(obj.ude_takes, actions, seed, replace=request.take_number == 1 and not request.keep_before)
    status.info = summary(result)
    return result


def summary(result: ap.Result) -> str:
    text = (f"{result.object}: {', '.join(result.actions)}, frames {result.first}-{result.last}")
    if result.warnings:
        text += " | " + " | ".join(result.warnings)
    return text


def _end_task() -> ap.Request | None:
    """The task has ended: the session is free again; returns the request it ran."""
    request = SESSION.request
    SESSION.task = SESSION.request = None
    _status().running = False
    return request


def _on_warning(line: str) -> None:
    SESSION.notes.append(line)


def _on_progress(stage: str, fraction: float) -> None:
    status = _status()
    status.stage, status.progress = stage, fraction


def _on_done(motions) -> None:
    notes, SESSION.notes = SESSION.notes, []
    motions = Generated(motions, notes)
    request, status = _end_task(), _status()
    try:
        with bpy.context.temp_override(**_window_override()):
            result = finish(request, motions, status)
            bpy.ops.ed.undo_push(message="UDE Generate")
        for w in result.warnings:
            report(w, "WARNING")
        report(f"generated {result.last - result.first + 1} frames onto {result.object}", "INFO")
    except UDEError as e:
        status.error = one_line(e)
        report(status.error)
    except Exception as e:  # noqa: BLE001 - never leave Blender with a dead timer and no word
        traceback.print_exc()
        status.error = one_line(e)
        report(status.error)


def _on_error(line: str) -> None:
    _end_task()
    _status().error = line
    report(line)


def _on_cancelled() -> None:
    _end_task()
    _status().info = "cancelled"


def _drain():
    """Timer callback: progress and results from the worker, on the main thread."""
    if SESSION.task is None:
        return None
    try:
        interval = worker.drain(SESSION.task, _on_progress, _on_done, _on_error, _on_cancelled, POLL_SECONDS,
                                _on_warning)
    except Exception as e:  # noqa: BLE001
        traceback.print_exc()
        SESSION.task = SESSION.request = None
        status = _status()
        status.running, status.error = False, one_line(e)
        return None
    _redraw()
    return interval


def start(request: ap.Request, work) -> Task:
    status = _status()
    status.running, status.stage, status.progress, status.error, status.info = True, "starting", 0.0, "", ""
    SESSION.request, SESSION.notes = request, []
    SESSION.task = Task(work, "UDE generate").start()
    if not bpy.app.timers.is_registered(_drain):
        bpy.app.timers.register(_drain, first_interval=POLL_SECONDS)
    return SESSION.task


def cancel() -> bool:
    task = SESSION.task
    if task is None:
        return False
    task.cancel()
    SESSION.stopping, SESSION.task, SESSION.request = task, None, None
    status = _status()
    status.running, status.stage, status.progress, status.info = False, "", 0.0, "cancelled"
    _redraw()
    return True


CLOSED_WHILE_GENERATING = "cancelled: the file was closed while generating"


@persistent
def _on_load_pre(*_args):
    if cancel():  # the request points into the file being closed
        SESSION.closed = True
        print(f"UDE: {CLOSED_WHILE_GENERATING}")


@persistent
def _on_load_post(*_args):
    if SESSION.closed:  # said in the new file's status, which loading has reset
        SESSION.closed = False
        _status().info = CLOSED_WHILE_GENERATING


# --- operators -------------------------------------------------------------------------

class EngineOperator:
    """Generate, More Takes and Regenerate Segment (a mixin of bpy.types.Operator): when none
    runs, self.prepare(context) -> (Request, work) on the main thread, then launch()."""

    synchronous: BoolProperty(name="Synchronous", options={"HIDDEN", "SKIP_SAVE"},
                              description="Run on the main thread (so by default in background mode)")
    threaded: BoolProperty(name="Threaded", options={"HIDDEN", "SKIP_SAVE"},
                           description="Run in a worker thread even in background mode, where timers "
                                       "do not fire: the caller then calls the timer (tests do)")

    def execute(self, context):
        if SESSION.busy():
            self.report({"ERROR"}, "a generation is already running: wait for it or cancel it")
            return {"CANCELLED"}
        if SESSION.stopping is not None and SESSION.stopping.thread.is_alive():
            self.report({"ERROR"}, "the cancelled generation is still stopping; try again in a moment")
            return {"CANCELLED"}
        status = context.window_manager.ude_status
        status.error = status.info = ""
        try:
            request, work = self.prepare(context)
        except UDEError as e:
            return fail(self, context, e)
        return launch(self, context, request, work)


class UDE_OT_generate(EngineOperator, bpy.types.Operator):
    bl_idname = "ude.generate"
    bl_label = "Generate"
    bl_description = "Generate motion from the segments onto the armature (a new action; nothing is overwritten)"
    bl_options = {"REGISTER", "UNDO"}

    def prepare(self, context):
        request = build_request(context)
        return request, make_work(request)


def fail(op, context, e: BaseException) -> set[str]:
    """One line for the user in the status and the report (the traceback only for bugs)."""
    if not isinstance(e, UDEError):
        traceback.print_exc()
    status = context.window_manager.ude_status
    status.error = one_line(e)
    op.report({"ERROR"}, status.error)
    return {"CANCELLED"}


def launch(op, context, request: ap.Request, work) -> set[str]:
    """Run the engine's half in the worker thread, its result applied by the timer; in
    background mode (or asked to be synchronous) on this thread, unless op.threaded (the
    properties of EngineOperator)."""
    if op.threaded or not (bpy.app.background or op.synchronous):
        start(request, work)
        return {"FINISHED"}
    status = context.window_manager.ude_status

    def progress(stage, fraction):
        status.stage, status.progress = str(stage), float(fraction)

    notes: list[str] = []
    try:
        motions = Generated(run_sync(work, progress, warn=notes.append), notes)
        result = finish(request, motions, status)
    except Exception as e:  # noqa: BLE001 - one line for the user, the traceback for bugs
        return fail(op, context, e)
    for w in result.warnings:
        op.report({"WARNING"}, w)
    op.report({"INFO"}, f"generated {result.last - result.first + 1} frames onto {result.object}")
    return {"FINISHED"}


class UDE_OT_cancel(bpy.types.Operator):
    bl_idname = "ude.cancel"
    bl_label = "Cancel"
    bl_description = "Stop the running generation; the scene stays as it was"

    def execute(self, context):
        if not cancel():
            self.report({"WARNING"}, "nothing is running")
            return {"CANCELLED"}
        self.report({"INFO"}, "generation cancelled")
        return {"FINISHED"}


class UDE_OT_report(bpy.types.Operator):
    bl_idname = "ude.report"
    bl_label = "Report"
    bl_options = {"INTERNAL"}

    message: StringProperty()
    kind: StringProperty(default="ERROR")

    def execute(self, context):
        self.report({self.kind if self.kind in ("ERROR", "WARNING", "INFO") else "INFO"}, self.message)
        return {"FINISHED"}


class UDE_OT_segment_add(bpy.types.Operator):
    bl_idname = "ude.segment_add"
    bl_label = "Add Segment"
    bl_description = "Add a text or audio segment at the end of the chain"
    bl_options = {"REGISTER", "UNDO"}

    kind: EnumProperty(items=[("TEXT", "Text", ""), ("AUDIO", "Audio", "")])

    def execute(self, context):
        s = context.scene.ude
        item = s.segments.add()
        item.kind = self.kind
        if self.kind == "AUDIO":
            strips = sequencer.sound_strips(getattr(context, "sequencer_scene", None) or context.scene)
            if strips:
                item.source, item.strip = "STRIP", strips[0].name
            else:
                item.source = "FILE"
        s.active_segment = len(s.segments) - 1
        return {"FINISHED"}


class UDE_OT_segment_remove(bpy.types.Operator):
    bl_idname = "ude.segment_remove"
    bl_label = "Remove Segment"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return len(context.scene.ude.segments) > 0

    def execute(self, context):
        s = context.scene.ude
        s.segments.remove(s.active_segment)
        s.active_segment = min(s.active_segment, len(s.segments) - 1)
        return {"FINISHED"}


class UDE_OT_segment_move(bpy.types.Operator):
    bl_idname = "ude.segment_move"
    bl_label = "Move Segment"
    bl_options = {"REGISTER", "UNDO"}

    direction: EnumProperty(items=[("UP", "Up", ""), ("DOWN", "Down", "")])

    def execute(self, context):
        s = context.scene.ude
        i = s.active_segment
        j = i - 1 if self.direction == "UP" else i + 1
        if 0 <= i < len(s.segments) and 0 <= j < len(s.segments):
            s.segments.move(i, j)
            s.active_segment = j
        return {"FINISHED"}


def _target(context):
    obj = context.scene.ude.target
    return obj if obj is not None and obj.type == "ARMATURE" else None


class UDE_OT_detect_mapping(bpy.types.Operator):
    bl_idname = "ude.detect_mapping"
    bl_label = "Detect Bones"
    bl_description = "Fill the bone mapping by recognising the rig's naming (Mixamo, Rigify, Unreal, BVH, SMPL)"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _target(context) is not None

    def execute(self, context):
        obj = _target(context)
        try:
            m = mp.detect(obj.data.bones.keys(), presets(), repr(obj.name))
        except UDEError as e:
            self.report({"ERROR"}, one_line(e))
            return {"CANCELLED"}
        props.fill_rig(obj.ude_rig, m.bones, m.root, m.preset)
        self.report({"INFO"}, f"{obj.name}: {len(m.bones)} joints found ({m.preset})")
        return {"FINISHED"}


def _preset_items(self, context):
    items = [(p.key, p.name, p.description) for p in presets()]
    _preset_items.cache = items  # Blender needs the strings kept alive
    return items or [("", "(no presets)", "")]


class UDE_OT_load_preset(bpy.types.Operator):
    bl_idname = "ude.load_preset"
    bl_label = "Load Mapping Preset"
    bl_options = {"REGISTER", "UNDO"}
    bl_property = "preset"

    preset: EnumProperty(name="Preset", items=_preset_items)

    @classmethod
    def poll(cls, context):
        return _target(context) is not None

    def invoke(self, context, event):
        context.window_manager.invoke_search_popup(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        obj = _target(context)
        preset = next((p for p in presets() if p.key == self.preset), None)
        if preset is None:
            self.report({"ERROR"}, f"no preset {self.preset!r}")
            return {"CANCELLED"}
        m = mp.resolve(preset, obj.data.bones.keys())
        props.fill_rig(obj.ude_rig, m.bones, m.root, m.preset)
        self.report({"INFO"}, f"{preset.name}: {len(m.bones)} of {len(preset.bones)} bones found")
        return {"FINISHED"}


class UDE_OT_save_preset(bpy.types.Operator):
    bl_idname = "ude.save_preset"
    bl_label = "Save Mapping Preset"
    bl_description = "Save the bone mapping table as a preset for other rigs named the same way"

    name: StringProperty(name="Name", default="My rig")
    overwrite: BoolProperty(name="Overwrite", description="Replace a preset of the same name", default=False)

    @classmethod
    def poll(cls, context):
        obj = _target(context)
        return obj is not None and bool(props.rig_bones(obj.ude_rig))

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        obj = _target(context)
        m = mapping_from_table(obj)
        preset = mp.Preset(self.name, m.bones, m.root, m.geometry, m.properties,
                           f"saved from {obj.name}", 50, mp.slug(self.name) if self.name.strip() else "")
        try:
            path = mp.save_preset(prefs.user_dir("rig_presets"), preset, overwrite=self.overwrite)
        except (UDEError, OSError) as e:
            self.report({"ERROR"}, one_line(e))
            return {"CANCELLED"}
        obj.ude_rig.preset = path.stem
        self.report({"INFO"}, f"saved {path}")
        return {"FINISHED"}


class UDE_OT_create_smpl(bpy.types.Operator):
    bl_idname = "ude.create_smpl_armature"
    bl_label = "Create SMPL Armature"
    bl_description = "Add an SMPL-24 armature with a body and make it the target"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from . import blender_rig

        s = context.scene.ude
        try:
            obj = blender_rig.create_smpl_armature(context.collection or context.scene.collection, body=s.body,
                                                   smpl_model=prefs.smpl_model(context))
        except UDEError as e:
            self.report({"ERROR"}, one_line(e))
            return {"CANCELLED"}
        s.target = obj
        return {"FINISHED"}


classes = (UDE_OT_generate, UDE_OT_cancel, UDE_OT_report, UDE_OT_segment_add, UDE_OT_segment_remove,
           UDE_OT_segment_move, UDE_OT_detect_mapping, UDE_OT_load_preset, UDE_OT_save_preset,
           UDE_OT_create_smpl)


STOP_SECONDS = 3.0  # how long disabling waits for the worker threads to end


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    for handlers, handler in ((bpy.app.handlers.load_pre, _on_load_pre), (bpy.app.handlers.load_post, _on_load_post)):
        if handler not in handlers:
            handlers.append(handler)
    worker.RELAY.install()


def unregister():
    """Everything register() and Generate put in place goes: the threads are told to stop
    and waited for (a model load cannot be interrupted inside torch: it ends by itself and
    touches no bpy), the timer and the handlers removed, the warnings hook put back."""
    tasks = [t for t in (SESSION.task, SESSION.stopping, SESSION.preload) if t is not None]
    cancel()
    end = time.monotonic() + STOP_SECONDS
    for task in tasks:
        task.stop(max(0.0, end - time.monotonic()))
    SESSION.stopping = SESSION.preload = None  # a new session starts anew
    SESSION.notes = []
    worker.RELAY.uninstall()
    if bpy.app.timers.is_registered(_drain):
        bpy.app.timers.unregister(_drain)
    if _on_load_pre in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_on_load_pre)
    if _on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_on_load_post)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
