"""Headless batch: generate motion onto a rig and write .blend / FBX / glTF / BVH / a preview.

    python -m ude_blender.batch --text "a person waves" --seconds 4 --audio song.wav \\
        --start 10 --end 30 --rig smpl --out wave.blend --export wave.fbx --render wave.mp4
    python -m ude_blender.batch --job jobs.toml --shard 0/4     # the first of four farm nodes

The generation options are those of `ude generate` (--text/--seconds, --audio/--start/--end,
--job, --seed, --samples, --decoder, --steps, --temperature, --top-k, --top-p, --drafts,
--music-drafts, --model, --text-weights); or --motion FILE puts a motion file (.npz,
humanoid .bvh) onto the rig instead, retargeted the same way (--no-cleanup: its feet as
they are). Add-on options: --rig smpl|FILE.blend[:OBJECT], --out FILE.blend, --export
FILE.fbx|.glb|.gltf|.bvh, --render FILE.mp4 (Workbench: renders without a GPU), --fps,
--in-place, --nla, --body.
An audio segment also lands in the scene's sequencer as a sound strip playing exactly the
part used, where it is used, and the frame range covers the motion, so a render carries
the music in sync.

In a job file each [[jobs]] table may carry the add-on's keys next to its segments:
`rig`, `export`, `render`, `fps`, `in_place`, `nla`, `body` (paths relative to the job
file); its `out` may name a .blend, .npz, .fbx, .glb, .gltf, .bvh or .mp4 file.
--shard I/N keeps jobs I, I+N, I+2N, ... (I counts from 0), so N machines split a list.

Inside Blender: blender -b --python-expr "from bl_ext.user_default.ude_blender import batch; batch.main()" -- ARGS
User errors print one line and exit with status 2; outputs appear only when complete.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from .pure import engine
from .pure.engine import Options, Segment, UDEError, job as jobmod

EXIT_USER_ERROR = 2
EXPORTS = (".fbx", ".glb", ".gltf", ".bvh")
MOTION_FILES = (".npz", ".bvh")  # what --motion reads (motion_file.load)
_JOB_KEYS = {"rig", "export", "render", "fps", "in_place", "nla", "body", "blend"}


@dataclass
class BatchJob:
    """One job of the headless batch: what to generate, onto which rig, and what to write."""

    segments: tuple[Segment, ...]
    options: Options
    rig: str = "smpl"
    blend: str = ""
    exports: list[str] = field(default_factory=list)
    render: str = ""
    motion: str = ""  # .npz of the generated SMPL motion
    source: str = ""  # --motion: a motion file (.npz or .bvh) applied instead of generating
    cleanup: bool = True  # --motion: plant the feet of a file that has no contacts
    fps: float | None = None
    in_place: bool = False
    nla: bool = False
    body: str = "STAND_IN"
    name: str = ""
    render_size: tuple[int, int] = (320, 240)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ude_blender.batch",
                                description="Generate UDE motion onto a rig, headless.")
    engine.module("cli").add_generate_arguments(p.add_argument_group("generation (as `ude generate`)"))
    b = p.add_argument_group("Blender")
    b.add_argument("--rig", default="smpl", help="smpl (a new SMPL armature) or FILE.blend[:OBJECT]")
    b.add_argument("--body", choices=("stand-in", "smpl", "none"), default="stand-in",
                   help="body of a new SMPL armature (smpl needs --smpl-model and smplx)")
    b.add_argument("--smpl-model", default="", help="your SMPL_NEUTRAL.pkl, for --body smpl")
    b.add_argument("--out", help="write the scene to this .blend")
    b.add_argument("--export", action="append", default=[], help="also export FILE.fbx, .glb, .gltf or .bvh")
    b.add_argument("--render", help="render a preview movie (.mp4) with the music")
    b.add_argument("--render-size", default="320x240", help="preview size, WxH (default 320x240)")
    b.add_argument("--fps", type=float, help="scene frame rate (default: the scene's)")
    b.add_argument("--in-place", action="store_true", help="no travel: the rig stays over its spot")
    b.add_argument("--nla", action="store_true", help="one NLA strip per segment")
    b.add_argument("--shard", help="I/N: run only jobs I, I+N, ... of the list (I from 0)")
    b.add_argument("--motion", metavar="FILE",
                   help="put this motion file (.npz of `ude generate`, or a humanoid .bvh) onto the rig "
                        "instead of generating")
    return p


def parse_shard(text: str | None) -> tuple[int, int]:
    if not text:
        return 0, 1
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise UDEError(f"--shard must look like I/N, got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise UDEError(f"--shard {text}: need N >= 1 and 0 <= I < N")
    return i, n


def _route(task: BatchJob, path: str, where: str) -> None:
    suffix = Path(path).suffix.lower()
    if suffix == ".blend":
        task.blend = path
    elif suffix in EXPORTS:
        task.exports.append(path)
    elif suffix == ".mp4":
        task.render = path
    elif suffix == ".npz":
        task.motion = path
    else:
        raise UDEError(f"{where}: {path}: output must be .blend, .npz, .mp4 or one of {', '.join(EXPORTS)}")


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise UDEError(f"--render-size must look like 320x240, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise UDEError(f"--render-size {text}: each side must be 16..4096")
    return w, h


def tasks_from_args(a) -> list[BatchJob]:
    body = {"stand-in": "STAND_IN", "smpl": "SMPL", "none": "NONE"}[a.body]
    common = dict(rig=a.rig, fps=a.fps, in_place=a.in_place, nla=a.nla, body=body,
                  render_size=parse_size(a.render_size))
    cli = engine.module("cli")
    if a.motion:
        if a.job or a.text is not None or a.audio is not None:
            raise UDEError("give either --motion or --text/--audio/--job, not both")
        task = BatchJob((), cli.options_from_args(a), source=os.path.abspath(a.motion),
                        cleanup=a.cleanup is not False, **common)
        for path in ([a.out] if a.out else []) + a.export + ([a.render] if a.render else []):
            _route(task, path, "command line")
        return [task]
    segments = cli.segments_from_args(a)
    if a.job:
        jobs = jobmod.load_job_file(a.job)
        base = Path(a.job).resolve().parent
        i, n = parse_shard(a.shard)
        tasks = []
        for k, job in list(enumerate(jobs))[i::n]:
            where = f"{a.job}: jobs[{k}]"
            unknown = set(job.extra) - _JOB_KEYS
            if unknown:
                raise engine.errors.unknown_keys(where, unknown)
            if job.regenerate is not None:
                raise UDEError(f"{where}: `from` and `regenerate` are for `ude generate --job`; put the "
                               "motion it writes onto a rig with --motion")
            task = BatchJob(job.segments, cli.options_from_args(a, job.options), name=f"job {k}", **common)
            extra = job.extra

            def rel(value, key):
                if not isinstance(value, str):
                    raise UDEError(f"{where}.{key} must be a string")
                return value if Path(value).is_absolute() else str(base / value)

            if "rig" in extra:
                rig = extra["rig"]
                task.rig = rig if rig == "smpl" else rel(rig, "rig")
            for key in ("blend", "export", "render"):
                if key in extra:
                    _route(task, rel(extra[key], key), where)
            if job.out:
                _route(task, job.out, where)
            if "fps" in extra:
                fps = extra["fps"]
                if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 1 <= fps <= 1000:
                    raise UDEError(f"{where}.fps must be a frame rate between 1 and 1000, got {fps!r}")
                task.fps = float(fps)
            for key in ("in_place", "nla"):
                if key in extra:
                    if not isinstance(extra[key], bool):
                        raise UDEError(f"{where}.{key} must be true or false")
                    setattr(task, key, extra[key])
            if "body" in extra:
                if extra["body"] not in ("stand-in", "smpl", "none"):
                    raise UDEError(f"{where}.body must be stand-in, smpl or none")
                task.body = {"stand-in": "STAND_IN", "smpl": "SMPL", "none": "NONE"}[extra["body"]]
            tasks.append(task)
        if a.out or a.export or a.render:
            if len(tasks) != 1:
                raise UDEError("--out/--export/--render name one file but the job list has several jobs")
            for path in ([a.out] if a.out else []) + a.export + ([a.render] if a.render else []):
                _route(tasks[0], path, "command line")
        return tasks
    if a.shard:
        raise UDEError("--shard needs --job")
    task = BatchJob(segments, cli.options_from_args(a), **common)
    for path in ([a.out] if a.out else []) + a.export + ([a.render] if a.render else []):
        _route(task, path, "command line")
    return [task]


def check_task(task: BatchJob) -> None:
    for i, seg in enumerate(task.segments):
        seg.validate(f"segment {i + 1}")
        if seg.kind == "audio" and not os.path.isfile(seg.path):
            raise UDEError(f"segment {i + 1}: audio file {seg.path} not found")
    task.options.validate()
    if not (task.blend or task.exports or task.render or task.motion):
        raise UDEError(f"{task.name or 'job'}: nothing to write: give --out, --export or --render")
    for path in [task.blend, task.render, task.motion, *task.exports]:
        if path and not Path(path).resolve().parent.is_dir():
            raise UDEError(f"{path}: folder {Path(path).resolve().parent} does not exist")
    if task.source:
        if os.path.splitext(task.source)[1].lower() not in MOTION_FILES:
            raise UDEError(f"--motion {task.source}: not a motion file (use .npz or .bvh)")
        if not os.path.isfile(task.source):
            raise UDEError(f"--motion {task.source}: file not found")
    if task.rig != "smpl":
        blend, _ = split_rig(task.rig)
        if not os.path.isfile(blend):
            raise UDEError(f"--rig {task.rig}: file {blend} not found")
    if task.fps is not None and not 1 <= task.fps <= 240:
        raise UDEError(f"fps must be between 1 and 240, got {task.fps}")


def split_rig(spec: str) -> tuple[str, str]:
    """FILE.blend[:OBJECT] -> (file, object name or "")."""
    head, sep, tail = spec.rpartition(":")
    if sep and head.lower().endswith(".blend"):
        return head, tail
    return spec, ""


# --- the Blender side --------------------------------------------------------------------

def _scene_for(task: BatchJob, smpl_model: str):
    import bpy

    if task.rig == "smpl":
        bpy.ops.wm.read_factory_settings(use_empty=True)
        return bpy.context.scene, None
    blend, name = split_rig(task.rig)
    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(blend), load_ui=False)
    scene = bpy.context.scene
    if name:
        obj = bpy.data.objects.get(name)
        if obj is None or obj.type != "ARMATURE":
            raise UDEError(f"{blend}: no armature named {name!r}")
    else:
        arms = [o for o in scene.objects if o.type == "ARMATURE"]
        if len(arms) != 1:
            found = ", ".join(o.name for o in arms) or "none"
            raise UDEError(f"{blend}: name the armature as {blend}:OBJECT (armatures: {found})")
        obj = arms[0]
    return scene, obj


def _set_fps(scene, fps: float) -> None:
    # Whole rates go in fps; 23.976 and friends as 24000/1001-style fps_base.
    whole = round(fps)
    if abs(fps - whole) < 1e-6:
        scene.render.fps, scene.render.fps_base = int(whole), 1.0
    else:
        scene.render.fps = int(round(fps * 1.001))
        scene.render.fps_base = scene.render.fps / fps


def run_task(task: BatchJob, pipe, smpl_model: str = "", progress=None) -> dict:
    import bpy

    from . import apply as ap
    from .pure import mapping as mp
    from . import sequencer

    from .pure.engine import errors

    check_task(task)
    notes: list[str] = []
    if task.source:
        from . import motion_file

        motions = [motion_file.load(task.source, task.cleanup)]
    else:
        with errors.user_warnings(notes.append):
            motions = pipe.generate(list(task.segments), task.options, progress=progress)
    scene, obj = _scene_for(task, smpl_model)
    if task.fps:
        _set_fps(scene, task.fps)
    mapping = None
    if obj is not None:
        mapping = mp.detect(obj.data.bones.keys(), ap.bundled_presets(), repr(obj.name))
    if task.source:
        request = motion_file.file_request(scene, task.source, obj, mapping, in_place=task.in_place,
                                           cleanup=task.cleanup, body=task.body, smpl_model=smpl_model)
    else:
        labels = tuple(s.prompt if s.kind == "text" else Path(s.path).name for s in task.segments)
        request = ap.Request(scene=scene.name, segments=task.segments, anchors=(None,) * len(task.segments),
                             labels=labels, options=task.options,
                             target_uid=obj.session_uid if obj is not None else None,
                             target_name=obj.name if obj is not None else "", mapping=mapping,
                             start_frame=float(scene.frame_start), in_place=task.in_place, nla=task.nla,
                             frame_range=True, body=task.body, smpl_model=smpl_model)
    result = ap.apply(request, motions)
    place = result.placement
    motion = motions[0]
    # Each audio segment plays from its own file, where its motion is on the timeline.
    for seg, (f0, _), (s, e, _) in zip(task.segments, place.segments, motion.segments if task.segments else ()):
        if seg.kind == "audio":
            start = seg.start or 0.0
            sequencer.add_sound_strip(scene, seg.path, start, start + (e - s) / motion.fps, f0)
    obj = bpy.data.objects[result.object]
    if task.motion:
        motion.save(task.motion)
    for path in task.exports:
        export(obj, scene, path)
    if task.render:
        render_preview(scene, obj, result, task.render, task.render_size)
    if task.blend:
        save_blend(task.blend)
    return {"object": result.object, "actions": result.actions, "frames": [result.first, result.last],
            "warnings": notes + result.warnings}


def _replace_from_temp(path: str, write) -> None:
    """Write through a temporary folder beside `path`; move the file into place when done,
    after the files written beside it (a .gltf's .bin)."""
    path = os.path.abspath(path)
    with tempfile.TemporaryDirectory(prefix=".ude-", dir=os.path.dirname(path)) as tmp:
        tmp_path = os.path.join(tmp, os.path.basename(path))
        write(tmp_path)
        if not os.path.isfile(tmp_path):
            raise UDEError(f"{path}: Blender wrote nothing")
        for name in os.listdir(tmp):
            if name != os.path.basename(path) and os.path.isfile(os.path.join(tmp, name)):
                os.replace(os.path.join(tmp, name), os.path.join(os.path.dirname(path), name))
        os.replace(tmp_path, path)


def save_blend(path: str) -> None:
    import bpy

    # Absolute paths survive the move out of the temporary folder.
    _replace_from_temp(path, lambda p: bpy.ops.wm.save_as_mainfile(filepath=p, copy=True, relative_remap=False,
                                                                  compress=True))


def _select_only(obj):
    import bpy

    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    for child in obj.children:
        child.select_set(True)
    bpy.context.view_layer.objects.active = obj


def export(obj, scene, path: str) -> None:
    import bpy

    suffix = Path(path).suffix.lower()
    _select_only(obj)

    def write(p):
        if suffix == ".fbx":
            # Custom properties carry the provenance: FBX keeps the object's (not the action's)
            bpy.ops.export_scene.fbx(filepath=p, use_selection=True, object_types={"ARMATURE", "MESH"},
                                     add_leaf_bones=False, bake_anim=True, bake_anim_use_all_actions=False,
                                     bake_anim_use_nla_strips=False, use_custom_props=True)
        elif suffix in (".glb", ".gltf"):
            # ... and glTF both the object's (node extras) and the action's (animation extras).
            # (.gltf: its buffers in a .bin beside it; the embedded format is hidden since 4.2)
            bpy.ops.export_scene.gltf(filepath=p, export_format="GLB" if suffix == ".glb" else "GLTF_SEPARATE",
                                      use_selection=True, export_animations=True, export_extras=True)
        elif suffix == ".bvh":
            bpy.ops.export_anim.bvh(filepath=p, frame_start=scene.frame_start, frame_end=scene.frame_end)
        else:
            raise UDEError(f"{path}: cannot export {suffix} (use {', '.join(EXPORTS)})")

    _replace_from_temp(path, write)


def _frame_camera(scene, obj, result, size):
    """A camera in front of the figure (it faces -Y) that keeps all of the motion in view."""
    import bpy
    import numpy as np

    points = []
    for f in np.linspace(result.first, result.last, 12).round().astype(int):
        scene.frame_set(int(f))
        mw = np.array(obj.matrix_world)
        points += [(mw @ np.r_[np.array(pb.head), 1])[:3] for pb in obj.pose.bones]
    pts = np.array(points)
    lo, hi = pts.min(0), pts.max(0)
    lo[2] = min(lo[2], 0.0)
    hi[2] += 0.15 * (hi[2] - lo[2])  # the head's top is above its bone's head
    center = (lo + hi) / 2
    cam_data = bpy.data.cameras.new("UDE preview")
    cam = bpy.data.objects.new("UDE preview", cam_data)
    scene.collection.objects.link(cam)
    half_h = np.arctan(cam_data.sensor_width / (2 * cam_data.lens))  # the wider side gets the sensor width
    half_v = np.arctan(np.tan(half_h) * size[1] / size[0])
    dist = 1.15 * max((hi[0] - lo[0]) / 2 / np.tan(half_h), (hi[2] - lo[2]) / 2 / np.tan(half_v))
    cam.location = (center[0], lo[1] - dist, center[2])
    cam.rotation_euler = (np.pi / 2, 0, 0)  # look along +Y
    scene.camera = cam
    floor = bpy.data.meshes.new("UDE floor")
    r = max(hi[0] - lo[0], hi[1] - lo[1], 2.0)
    c = center
    floor.from_pydata([(c[0] - r, c[1] - r, 0), (c[0] + r, c[1] - r, 0), (c[0] + r, c[1] + r, 0),
                       (c[0] - r, c[1] + r, 0)], [], [(0, 1, 2, 3)])
    scene.collection.objects.link(bpy.data.objects.new("UDE floor", floor))


def render_preview(scene, obj, result, path: str, size=(320, 240)) -> None:
    import bpy

    from . import sequencer

    if scene.camera is None:
        _frame_camera(scene, obj, result, size)
    r = scene.render
    r.engine = "BLENDER_WORKBENCH"
    r.resolution_x, r.resolution_y, r.resolution_percentage = size[0], size[1], 100
    if hasattr(r.image_settings, "media_type"):  # 5.0 splits images from videos
        r.image_settings.media_type = "VIDEO"
    r.image_settings.file_format = "FFMPEG"
    r.ffmpeg.format = "MPEG4"
    r.ffmpeg.codec = "H264"
    r.ffmpeg.audio_codec = "AAC" if sequencer.sound_strips(scene) else "NONE"
    r.use_file_extension = False

    def write(p):
        r.filepath = p
        bpy.ops.render.render(animation=True, scene=scene.name)

    _replace_from_temp(path, write)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    a = build_parser().parse_args(argv)
    try:
        tasks = tasks_from_args(a)
        for task in tasks:
            check_task(task)
        if not tasks:
            print("no jobs in this shard", file=sys.stderr)
            return 0
        from .pure import engine

        with engine.keep_triton_out():  # renders load Mesa's LLVM between generations
            pipe = None  # a motion file needs no model (nor torch)
            if any(not task.source for task in tasks):
                pipe = engine.load_pipeline(a.model) if not a.text_weights else \
                    engine.module("inference.pipeline").UDEPipeline.load(a.model, text_weights=a.text_weights)

            def progress(stage, fraction):
                print(f"  {stage}: {100 * fraction:.0f}%", file=sys.stderr)

            for task in tasks:
                info = run_task(task, pipe, a.smpl_model, progress)
                outs = [p for p in [task.blend, task.motion, task.render, *task.exports] if p]
                print(f"{', '.join(outs)}: {info['object']}, frames {info['frames'][0]}-{info['frames'][1]}"
                      + "".join(f"\n  warning: {w}" for w in info["warnings"]))
        return 0
    except UDEError as e:
        print(f"ude_blender.batch: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("ude_blender.batch: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
