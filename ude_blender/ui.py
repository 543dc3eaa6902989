"""The sidebar panel: 3D Viewport > Sidebar > UDE."""

from __future__ import annotations

import textwrap

import bpy

from . import ops, prefs, sequencer


class UDE_UL_segments(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_prop, index=0, flt_flag=0):
        row = layout.row(align=True)
        if item.kind == "TEXT":
            row.label(text="", icon="FONT_DATA")
            row.prop(item, "prompt", text="", emboss=False)
            row.label(text=f"{item.seconds:g} s")
        else:
            row.label(text="", icon="SOUND")
            row.label(text=item.strip if item.source == "STRIP" else (bpy.path.basename(item.filepath) or "(no file)"))


class UDE_UL_bones(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_prop, index=0, flt_flag=0):
        obj = context.scene.ude.target
        split = layout.split(factor=0.38)
        split.label(text=item.name)
        if obj is not None and obj.type == "ARMATURE":
            split.prop_search(item, "bone", obj.data, "bones", text="")
        else:
            split.prop(item, "bone", text="")


class UDE_UL_takes(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_prop, index=0, flt_flag=0):
        obj = data.id_data
        ad = obj.animation_data
        playing = item.action is not None and ad is not None and ad.action == item.action
        row = layout.row(align=True)
        if item.action is None:
            row.label(text=f"{item.name} (deleted)", icon="ERROR")
            return
        row.operator("ude.take_use", text="", icon="PLAY" if not playing else "RADIOBUT_ON",
                     emboss=not playing).index = index
        row.prop(item.action, "name", text="", emboss=False)
        row.label(text=f"seed {item.seed}")


def _wrapped(layout, text: str, icon: str = "NONE", width: int = 42):
    lines = textwrap.wrap(text, width) or [""]
    for i, line in enumerate(lines):
        layout.label(text=line, icon=icon if i == 0 else "BLANK1")


class UDE_PT_main(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "UDE"
    bl_label = "UDE Motion"

    def draw(self, context):
        ops.preload(prefs.model_dir(context))
        layout = self.layout
        s = context.scene.ude
        status = context.window_manager.ude_status
        layout.prop(s, "target")
        if s.target is None:
            row = layout.row()
            row.label(text="An SMPL armature will be created", icon="INFO")
            layout.prop(s, "body")

        layout.label(text="Segments (played in order)")
        row = layout.row()
        row.template_list("UDE_UL_segments", "", s, "segments", s, "active_segment", rows=3)
        col = row.column(align=True)
        col.operator("ude.segment_add", icon="FONT_DATA", text="").kind = "TEXT"
        col.operator("ude.segment_add", icon="SOUND", text="").kind = "AUDIO"
        col.operator("ude.segment_remove", icon="REMOVE", text="")
        col.separator()
        col.operator("ude.segment_move", icon="TRIA_UP", text="").direction = "UP"
        col.operator("ude.segment_move", icon="TRIA_DOWN", text="").direction = "DOWN"
        if 0 <= s.active_segment < len(s.segments):
            item = s.segments[s.active_segment]
            box = layout.box()
            box.prop(item, "kind", expand=True)
            if item.kind == "TEXT":
                box.prop(item, "prompt", text="")
                box.prop(item, "seconds")
            else:
                box.prop(item, "source", expand=True)
                if item.source == "STRIP":
                    seq_scene = getattr(context, "sequencer_scene", None) or context.scene
                    if seq_scene.sequence_editor is not None:
                        box.prop_search(item, "strip", seq_scene.sequence_editor,
                                        "strips_all" if hasattr(seq_scene.sequence_editor, "strips_all")
                                        else "sequences_all", text="Strip", icon="SOUND")
                    else:
                        box.label(text="The scene has no sequencer strips", icon="ERROR")
                else:
                    box.prop(item, "filepath")
                    row = box.row(align=True)
                    row.prop(item, "start")
                    row.prop(item, "end")
                box.prop(item, "audio_prompt", icon="FONT_DATA")

        col = layout.column(align=True)
        row = col.row(align=True)
        row.prop(s, "seed")
        row.prop(s, "variations")
        row = col.row(align=True)
        row.prop(s, "decoder", expand=True)
        if s.decoder == "dmd":
            col.prop(s, "steps")

        if status.running:
            row = layout.row(align=True)
            row.progress(factor=status.progress, type="BAR",
                         text=f"{status.stage or 'working'} {status.progress * 100:.0f}%")
            row.operator("ude.cancel", text="", icon="X")
        else:
            row = layout.row(align=True)
            row.operator("ude.generate", icon="PLAY")
            row.operator("ude.apply_motion_file", icon="IMPORT", text="")
        if status.error:
            box = layout.box()
            _wrapped(box, status.error, "ERROR")
        elif status.info:
            _wrapped(layout.column(), status.info, "INFO")


class UDE_PT_takes(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "UDE"
    bl_label = "Takes"
    bl_parent_id = "UDE_PT_main"

    @classmethod
    def poll(cls, context):
        t = context.scene.ude.target
        return t is not None and t.type == "ARMATURE" and len(t.ude_takes.items) > 0

    def draw(self, context):
        layout = self.layout
        s = context.scene.ude
        takes = s.target.ude_takes
        layout.template_list("UDE_UL_takes", "", takes, "items", takes, "active", rows=3)
        busy = context.window_manager.ude_status.running
        row = layout.row(align=True)
        row.enabled = not busy
        op = row.operator("ude.take_keep", icon="CHECKMARK", text="Keep")
        op.index, op.discard_others = takes.active, s.discard_takes
        row.prop(s, "discard_takes", text="Delete Others", toggle=True)
        row = layout.row(align=True)
        row.enabled = not busy
        row.operator("ude.take_more", icon="ADD", text=f"{s.variations} More").count = s.variations
        if len(s.segments) and 0 <= s.active_segment < len(s.segments):
            row.operator("ude.segment_regenerate", icon="FILE_REFRESH",
                         text=f"Redo Segment {s.active_segment + 1}").index = s.active_segment


class UDE_PT_output(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "UDE"
    bl_label = "Timeline"
    bl_parent_id = "UDE_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        s = context.scene.ude
        col = self.layout.column()
        col.prop(s, "start")
        col.prop(s, "frame_range")
        col.prop(s, "nla")
        col.prop(s, "in_place")
        col.prop(s, "scale_root")
        col.prop(s, "cleanup")
        col.prop(s, "beat_sync")
        row = col.row()
        row.active = s.beat_sync
        row.prop(s, "beat_accent")
        col.prop(s, "prompt_weight")
        scene = context.scene
        n = len(sequencer.sound_strips(getattr(context, "sequencer_scene", None) or scene))
        col.label(text=f"{sequencer.fps_of(scene):g} fps, {n} sound strip(s)")


class UDE_PT_mapping(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "UDE"
    bl_label = "Bone Mapping"
    bl_parent_id = "UDE_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    @classmethod
    def poll(cls, context):
        t = context.scene.ude.target
        return t is not None and t.type == "ARMATURE"

    def draw(self, context):
        layout = self.layout
        obj = context.scene.ude.target
        rig = obj.ude_rig
        row = layout.row(align=True)
        row.operator("ude.detect_mapping", icon="VIEWZOOM")
        row.operator("ude.load_preset", icon="PRESET", text="Preset")
        row.operator("ude.save_preset", icon="FILE_TICK", text="Save")
        if len(rig.bones) == 0:
            layout.label(text="Detected on Generate, or press Detect", icon="INFO")
            return
        if rig.preset:
            layout.label(text=f"From: {rig.preset}")
        layout.template_list("UDE_UL_bones", "", rig, "bones", rig, "active", rows=6)
        layout.prop_search(rig, "root", obj.data, "bones")


classes = (UDE_UL_segments, UDE_UL_bones, UDE_UL_takes, UDE_PT_main, UDE_PT_takes, UDE_PT_output, UDE_PT_mapping)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)

