"""Pictures of motion: a strip of frames on the add-on's stand-in body, rendered headless.

    python -m ude_research.pictures MOTION.npz OUT.png [--beats 0.5,1.0,...] [--tiles 8] [--size 1200x250]

Each tile is one moment of the motion, rendered with Workbench (no GPU needed) on the SMPL
armature and stand-in body that the add-on builds, keyed by the add-on's own code: the
pictures show what a user sees. The camera keeps one angle and scale for the whole strip
and follows the figure across a checker floor, so the figure stays large and the floor
shows how far it travels. Under the tiles runs the motion's time line: text segments blue,
music segments orange, the song's beats as dark ticks, each tile's moment as a dot; a tile
whose moment is on a beat gets an orange frame.

`make demo` renders the demo's three motions with this, each in its own process (see
`render`); `python -m ude_research.demo --pictures docs/images` writes the README's copies.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError

TIMELINE_PX = 26
GAP_PX = 2  # between tiles
BACKGROUND = (0.97, 0.97, 0.96)
TEXT_COLOUR, MUSIC_COLOUR = (0.62, 0.77, 0.91), (0.96, 0.76, 0.50)
BEAT_COLOUR, DOT_COLOUR = (0.80, 0.38, 0.05), (0.20, 0.22, 0.26)
AZIMUTH, ELEVATION = np.radians(30.0), np.radians(20.0)  # the camera: front-left, a little above


# --- what to show (no bpy) ----------------------------------------------------------------

def beat_times(motion, segments) -> np.ndarray:
    """The song's beats in motion seconds, as the engine hears them, for each music segment.

    Beat sync keeps a music segment exactly as long as its music, so a beat at song time s
    of a segment starting at `start` lands at the segment's first frame plus s - start.
    """
    from ude_core.conditions.audio import AUDIO_FPS, features_from_file, music_beats

    out = []
    for seg, (first, end, _) in zip(segments, np.asarray(motion.segments).reshape(-1, 3)):
        if seg.kind != "audio":
            continue
        beats = music_beats(features_from_file(seg.path, seg.start, seg.end)) / AUDIO_FPS
        t = first / motion.fps + beats
        out.append(t[t < end / motion.fps])
    return np.concatenate(out) if out else np.zeros(0)


def tile_times(seconds: float, tiles: int, beats, music_spans) -> tuple[np.ndarray, np.ndarray]:
    """Each tile's moment and whether it is on a beat.

    Tile i shows the middle of the i-th of `tiles` equal stretches, so that on the time line
    under the strip its moment sits under the tile; inside music it moves to the nearest
    beat of its stretch, if there is one, to show the pose the beat sync puts there.
    """
    step = seconds / tiles
    times = (np.arange(tiles) + 0.5) * step
    on_beat = np.zeros(tiles, dtype=bool)
    beats = np.asarray(beats, dtype=np.float64)
    for i, t in enumerate(times):
        in_music = any(a <= t < b for a, b in music_spans)
        if in_music and len(beats):
            near = beats[np.argmin(np.abs(beats - t))]
            if abs(near - t) <= step / 2:
                times[i], on_beat[i] = near, True
    return times, on_beat


def timeline(width: int, seconds: float, spans, beats, times) -> np.ndarray:
    """The time line row (TIMELINE_PX, width, 3): segments, beat ticks and tile dots."""
    row = np.empty((TIMELINE_PX, width, 3))
    row[:] = BACKGROUND
    x = lambda t: int(np.clip(round(t / seconds * (width - 1)), 0, width - 1))  # noqa: E731
    mid = TIMELINE_PX // 2
    for a, b, kind in spans:
        row[mid - 4:mid + 4, x(a):x(b) + 1] = MUSIC_COLOUR if kind == "audio" else TEXT_COLOUR
    for t in beats:
        row[mid - 7:mid + 7, x(t)] = BEAT_COLOUR
    for t in times:
        c = x(t)
        row[2:6, max(c - 2, 0):c + 3] = DOT_COLOUR
    return row


# --- the Blender side (in its own process) ---------------------------------------------------

def _scene(motion):
    """An empty scene at the motion's rate with the stand-in SMPL rig keyed with `motion`."""
    import bpy

    from ude_blender import apply as ap
    from ude_core.inference.job import Options

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = int(round(motion.fps)), 1.0
    request = ap.Request(scene=scene.name, segments=(), anchors=(), labels=("picture",), options=Options())
    result = ap.apply(request, [motion])
    return scene, bpy.data.objects[result.object], result


def _points(scene, obj, frames) -> list[np.ndarray]:
    """World bone heads and tails (48, 3) of the rig at each (fractional) scene frame."""
    out = []
    for f in frames:
        scene.frame_set(int(np.floor(f)), subframe=float(f - np.floor(f)))
        mw = np.array(obj.matrix_world)
        local = np.array([list(pb.head) + [1.0] for pb in obj.pose.bones] +
                         [list(pb.tail) + [1.0] for pb in obj.pose.bones])
        out.append((local @ mw.T)[:, :3])
    return out


def _floor(scene, center, radius: float, spacing: float = 1.0, line: float = 0.025):
    """A light floor with grid lines a metre apart (Workbench shows material colours): the
    lines show the travel; a plain floor between them keeps the PNG small."""
    import bpy

    n = int(np.ceil(radius / spacing))
    c = np.round(np.asarray(center[:2]) / spacing) * spacing
    lo, hi = c - n * spacing, c + n * spacing
    verts, faces = [(lo[0], lo[1], 0), (hi[0], lo[1], 0), (hi[0], hi[1], 0), (lo[0], hi[1], 0)], [(0, 1, 2, 3)]
    for k in range(-n, n + 1):
        for axis in (0, 1):
            a = c[axis] + k * spacing - line / 2
            quad = [(a, lo[1 - axis]), (a + line, lo[1 - axis]), (a + line, hi[1 - axis]), (a, hi[1 - axis])]
            if axis == 1:
                quad = [(q[1], q[0]) for q in quad]
            i = len(verts)
            verts += [(x, y, 0.002) for x, y in quad]  # just above the floor, no z-fighting
            faces.append((i, i + 1, i + 2, i + 3))
    mesh = bpy.data.meshes.new("floor")
    mesh.from_pydata(verts, [], faces)
    for name, colour in (("floor", (0.92, 0.92, 0.90, 1)), ("floor lines", (0.70, 0.71, 0.72, 1))):
        mat = bpy.data.materials.new(name)
        mat.diffuse_color = colour
        mesh.materials.append(mat)
    mesh.polygons.foreach_set("material_index", [0] + [1] * (len(faces) - 1))
    scene.collection.objects.link(bpy.data.objects.new("floor", mesh))


def _camera(scene, points, size):
    """An orthographic camera at one angle, scaled so every tile's pose fits its tile.

    Returns the camera and, per tile, where it looks (the pelvis over the floor, at the
    height of the middle of all poses) so the figure stays centred as it travels.
    """
    import bpy

    forward = np.array([np.sin(AZIMUTH) * np.cos(ELEVATION), np.cos(AZIMUTH) * np.cos(ELEVATION),
                        -np.sin(ELEVATION)])  # from front-left (the figure faces -Y) towards +Y
    right = np.cross(forward, (0, 0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    roots = [p[0] * (1, 1, 0) for p in points]  # bone 0's head is the pelvis
    rel = np.concatenate([p - r for p, r in zip(points, roots)])
    rel = np.concatenate([rel, rel * (1, 1, 0)])  # the feet's shadows and the floor under them
    u, v = rel @ right, rel @ up
    margin = 0.14  # limbs and the head reach past their bones
    half_w = max(abs(u.min()), abs(u.max())) + margin
    lo, hi = v.min() - margin, v.max() + margin
    data = bpy.data.cameras.new("camera")
    data.type, data.sensor_fit = "ORTHO", "VERTICAL"
    data.ortho_scale = 1.04 * max(hi - lo, 2 * half_w * size[1] / size[0])
    data.clip_start, data.clip_end = 0.1, 100.0
    cam = bpy.data.objects.new("camera", data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    rot = np.stack([right, up, -forward], axis=1)  # a camera looks down its -Z
    targets = [r + up * (lo + hi) / 2 for r in roots]
    return cam, rot, targets


def _matrix(rot, loc):
    from mathutils import Matrix

    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, loc
    return Matrix(m.tolist())


def _look(scene):
    import bpy

    r = scene.render
    r.engine = "BLENDER_WORKBENCH"
    r.resolution_percentage = 100
    r.film_transparent = False
    r.dither_intensity = 0.0  # dither noise would take most of the PNG's bytes
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGB"
    scene.view_settings.view_transform = "Standard"  # colours as set, not tone-mapped
    scene.display.render_aa = "8"
    shading = scene.display.shading
    shading.light, shading.color_type = "STUDIO", "MATERIAL"
    # Lit from above in the world, not from the camera: the floor is bright, not grazed.
    shading.studio_light, shading.use_world_space_lighting = "outdoor.sl", True
    shading.show_shadows, shading.shadow_intensity = True, 0.35
    scene.world = bpy.data.worlds.new("world")
    scene.world.color = BACKGROUND


def _render_tile(scene, path: str) -> np.ndarray:
    import bpy

    scene.render.filepath = path
    bpy.ops.render.render(write_still=True, scene=scene.name)
    img = bpy.data.images.load(path)
    w, h = img.size
    px = np.empty(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)[::-1, :, :3]  # Blender's rows run bottom up


def _save_png(scene, pixels: np.ndarray, path: Path) -> None:
    import bpy

    h, w, _ = pixels.shape
    img = bpy.data.images.new("strip", w, h, alpha=False)
    rgba = np.concatenate([pixels[::-1], np.ones((h, w, 1))], axis=2).astype(np.float32)
    img.pixels.foreach_set(rgba.ravel())
    # Through the scene's PNG settings: full zlib compression (Image.save's is lighter), and
    # the Standard view leaves the pixels as they are.
    scene.render.image_settings.compression = 100
    img.save_render(str(path), scene=scene)


def strip(motion_path: str, out: str, beats=(), tiles: int = 8, size=(1200, 250)) -> None:
    """Render the strip of `tiles` moments of a motion .npz into the PNG `out`."""
    from ude_core.motion.motion import KIND_AUDIO, Motion

    motion = Motion.load(motion_path)
    width, height = size
    tile_w, tile_h = width // tiles, height - TIMELINE_PX
    if tile_w < 8 + GAP_PX or tile_h < 8:
        raise UDEError(f"--size {width}x{height} leaves no room for {tiles} tiles")
    segs = np.zeros((0, 3)) if motion.segments is None else np.asarray(motion.segments).reshape(-1, 3)
    spans = [(a / motion.fps, b / motion.fps, "audio" if k == KIND_AUDIO else "text") for a, b, k in segs]
    if not spans:
        spans = [(0.0, motion.seconds, "text")]
    times, on_beat = tile_times(motion.seconds, tiles, beats, [(a, b) for a, b, k in spans if k == "audio"])
    # Never past the last pose: the rig holds it over the motion's final frame.
    times = np.minimum(times, (motion.num_frames - 1) / motion.fps)
    scene, obj, result = _scene(motion)
    frames = result.first + times * motion.fps
    points = _points(scene, obj, frames)
    _look(scene)
    scene.render.resolution_x, scene.render.resolution_y = tile_w - GAP_PX, tile_h
    cam, rot, targets = _camera(scene, points, (tile_w - GAP_PX, tile_h))
    allp = np.concatenate(points)
    center = (allp.min(0) + allp.max(0)) / 2
    _floor(scene, center, max(np.ptp(allp[:, 0]), np.ptp(allp[:, 1])) / 2 + 15.0)
    pixels = np.empty((height, width, 3))
    pixels[:] = BACKGROUND
    with tempfile.TemporaryDirectory(prefix="ude-pictures-") as tmp:
        for i, (f, target) in enumerate(zip(frames, targets)):
            scene.frame_set(int(np.floor(f)), subframe=float(f - np.floor(f)))
            cam.matrix_world = _matrix(rot, target + rot[:, 2] * 20.0)  # 20 m back from what it frames
            tile = _render_tile(scene, os.path.join(tmp, f"tile{i}.png"))
            if on_beat[i]:
                border = 3
                tile[:border], tile[-border:], tile[:, :border], tile[:, -border:] = (BEAT_COLOUR,) * 4
            pixels[:tile_h, i * tile_w:i * tile_w + tile.shape[1]] = tile
    pixels[tile_h:] = timeline(width, motion.seconds, spans, beats, times)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _save_png(scene, pixels, out)


# --- running it -----------------------------------------------------------------------------

def render(motion_path, out, beats=(), tiles: int = 8, size=(1200, 250)) -> None:
    """Run `strip` in a fresh Python process.

    A render loads Mesa's LLVM; a process that has it and then imports triton (torch does,
    for the engine) crashes, and the other way round is no safer. The demo has torch, so
    its pictures are rendered next door.
    """
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
    cmd = [sys.executable, "-m", "ude_research.pictures", str(motion_path), str(out), "--tiles", str(tiles),
           "--size", f"{size[0]}x{size[1]}", "--beats", ",".join(f"{t:.4f}" for t in beats)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise UDEError(f"rendering {out} failed: {(r.stderr.strip().splitlines() or ['no message'])[-1]}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ude_research.pictures", description=__doc__.splitlines()[0])
    p.add_argument("motion", help="a motion .npz")
    p.add_argument("out", help="the strip, .png")
    p.add_argument("--beats", default="", help="beat times in motion seconds, comma-separated")
    p.add_argument("--tiles", type=int, default=8)
    p.add_argument("--size", default="1200x250", help="the whole strip, WxH pixels")
    a = p.parse_args(argv)
    try:
        w, h = (int(x) for x in a.size.lower().split("x"))
        beats = [float(t) for t in a.beats.split(",") if t.strip()]
    except ValueError:
        print("pictures: error: --size is WxH and --beats numbers separated by commas", file=sys.stderr)
        return 2
    try:
        if a.tiles < 1:
            raise UDEError("--tiles must be at least 1")
        strip(a.motion, a.out, beats, a.tiles, (w, h))
    except UDEError as e:
        print(f"pictures: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
