"""Any motion file onto the rig: an `.npz` of `ude generate` or a humanoid `.bvh`.

The file is read by the engine (ude_core.io.motion_file: SMPL-24 motion from an .npz, or
from any humanoid BVH through its bone-name detection) and then goes exactly the way a
generation goes: retargeted onto the panel's target (or a new SMPL armature), its feet
planted on the rig's own proportions, written as a new action with the previous one
stashed. A file without foot contacts (a BVH) is cleaned up by the engine first, as a
generation is, when Plant Feet is on; a BVH is turned to face forward from the origin and
put on the floor, as generated motion starts.
"""

from __future__ import annotations

import os

import bpy
from bpy.props import StringProperty

from . import apply as ap
from . import ops, prefs
from .pure import engine
from .pure.engine import Options, UDEError


def load(path: str, cleanup: bool = True):
    """The file as an SMPL-24 Motion, ready to retarget (a one-line UDEError if it is not)."""
    motion = engine.module("io.motion_file").load_motion_file(path)
    if os.path.splitext(path)[1].lower() == ".bvh":
        motion = motion.canonicalize()
    if cleanup and motion.contacts is None:
        motion = engine.module("post.cleanup").clean_motion(motion)
    return motion


def file_request(scene, path: str, target=None, mapping=None, *, start_frame: float | None = None,
                 in_place: bool = False, scale_root: bool = True, cleanup: bool = True, frame_range: bool = True,
                 body: str = "STAND_IN", smpl_model: str = "") -> ap.Request:
    return ap.Request(scene=scene.name, segments=(), anchors=(None,), labels=(os.path.basename(path),),
                      options=Options(cleanup=cleanup), target_uid=target.session_uid if target else None,
                      target_name=target.name if target else "", mapping=mapping,
                      start_frame=float(scene.frame_start if start_frame is None else start_frame),
                      in_place=in_place, scale_root=scale_root, frame_range=frame_range, body=body,
                      smpl_model=smpl_model, source=os.path.abspath(path))


def panel_request(context, path: str) -> ap.Request:
    """The panel's target and timeline settings for a motion file."""
    scene = context.scene
    s = scene.ude
    target, mapping = ops.panel_target(context)  # fails before the file is read
    start = scene.frame_start if s.start == "SCENE" else scene.frame_current
    return file_request(scene, path, target, mapping, start_frame=start, in_place=s.in_place,
                        scale_root=s.scale_root, cleanup=s.cleanup, frame_range=s.frame_range, body=s.body,
                        smpl_model=prefs.smpl_model(context))


class UDE_OT_apply_motion_file(bpy.types.Operator):
    bl_idname = "ude.apply_motion_file"
    bl_label = "Apply Motion File"
    bl_description = ("Put a motion file (.npz from `ude generate`, or a humanoid .bvh) onto the armature: "
                      "a new action, retargeted as a generation is; nothing is overwritten")
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="File", subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.npz;*.bvh", options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if ops.SESSION.busy():  # the running generation would then write onto the same rig
            self.report({"ERROR"}, "a generation is running: wait for it or cancel it, then apply the file")
            return {"CANCELLED"}
        status = context.window_manager.ude_status
        status.error = status.info = ""
        path = bpy.path.abspath(self.filepath)
        try:
            if not self.filepath:
                raise UDEError("choose a motion file (.npz or .bvh)")
            request = panel_request(context, path)
            motion = load(path, request.options.cleanup)
            result = ops.finish(request, [motion], status)
        except Exception as e:  # noqa: BLE001 - one line for the user (the traceback for bugs)
            return ops.fail(self, context, e)
        for w in result.warnings:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, f"{os.path.basename(path)}: {result.last - result.first + 1} frames onto "
                              f"{result.object}")
        return {"FINISHED"}


classes = (UDE_OT_apply_motion_file,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
