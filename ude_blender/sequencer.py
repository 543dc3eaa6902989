"""Sound strips: the exact part of a file a strip plays, and strips that play an exact part.

The arithmetic is in timeline.py; this is the bpy side (strips, paths, packed files).
"""

from __future__ import annotations

import math
import os

import bpy

from .pure import timeline
from .pure.engine import Segment, UDEError


def fps_of(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def all_strips(scene):
    ed = scene.sequence_editor
    if ed is None:
        return []
    # 4.4 renamed sequences_all to strips_all; 5.0 removed the old name.
    return list(getattr(ed, "strips_all", None) or getattr(ed, "sequences_all", []))


# 5.1 renamed a strip's range (frame_start to content_start, the final start and end to
# the handles, animation offsets to content trims) and 6.0 drops the old names.
_RENAMED = {"frame_start": "content_start", "frame_final_start": "left_handle",
            "frame_final_end": "right_handle", "frame_duration": "content_duration",
            "animation_offset_start": "content_trim_start", "animation_offset_end": "content_trim_end"}


def strip_attr(strip, old: str) -> str:
    """The name this Blender gives the strip value called `old` before 5.1."""
    new = _RENAMED[old]
    return new if hasattr(strip, new) else old


def sound_strips(scene):
    return [s for s in all_strips(scene) if s.type == "SOUND"]


def sound_file(strip) -> str:
    """The absolute path of the file a sound strip plays, or a UDEError saying why not."""
    sound = strip.sound
    if sound is None:
        raise UDEError(f"sound strip {strip.name!r} has no sound")
    if sound.packed_file is not None:
        raise UDEError(f"sound strip {strip.name!r} plays a sound packed into the .blend; unpack it "
                       "(File > External Data > Unpack Resources) so the engine can read it")
    raw = sound.filepath
    base = sound.library.filepath if sound.library else bpy.data.filepath
    path = bpy.path.abspath(raw, library=sound.library)
    if raw.startswith("//") and not base or path.startswith("//"):
        raise UDEError(f"sound strip {strip.name!r} uses a path relative to the .blend file ({raw}), "
                       "which is not saved yet: save the file or use an absolute path")
    path = os.path.normpath(path)
    if not os.path.isfile(path):
        raise UDEError(f"sound strip {strip.name!r}: file {path} not found")
    return path


def _is_retimed(strip) -> bool:
    keys = getattr(strip, "retiming_keys", None)
    if not keys or len(keys) == 0:
        return False
    frames = [k.timeline_frame for k in keys]
    # Two keys spanning the untouched length are the identity retiming.
    length = getattr(strip, strip_attr(strip, "frame_duration"))
    return not (len(frames) == 2 and abs((frames[-1] - frames[0]) - length) < 0.5)


def strip_segment(scene, name: str) -> tuple[Segment, float]:
    """The audio Segment a sound strip plays, and the scene frame where it starts playing."""
    strip = next((s for s in all_strips(scene) if s.name == name), None)
    if strip is None:
        raise UDEError(f"no strip named {name!r} in the sequencer of scene {scene.name!r}")
    if strip.type != "SOUND":
        raise UDEError(f"strip {name!r} is not a sound strip")
    if _is_retimed(strip):
        raise UDEError(f"sound strip {name!r} is retimed; generation needs it at normal speed")
    path = sound_file(strip)
    r = timeline.strip_range(name, *(getattr(strip, strip_attr(strip, k)) for k in (
        "frame_start", "frame_final_start", "frame_final_end", "animation_offset_start",
        "animation_offset_end", "frame_duration")),
        getattr(strip, "sound_offset", 0.0), fps_of(scene))  # 4.2 strips have no sound_offset
    return Segment("audio", path=path, start=r.start, end=r.end), r.frame


def add_sound_strip(scene, path: str, start: float, end: float, frame: float, name: str = "",
                    channel: int | None = None):
    """A strip playing file seconds [start, end) from (fractional) scene frame `frame` on."""
    fps = fps_of(scene)
    ed = scene.sequence_editor or scene.sequence_editor_create()
    first = math.ceil(frame - 1e-6)
    file_start = start + (first - frame) / fps  # what plays at the first whole frame
    values = timeline.strip_settings(file_start, end, first, fps)
    if channel is None:
        channel = 1 + max([s.channel for s in all_strips(scene)], default=0)
    strips = getattr(ed, "strips", None)
    if strips is None:
        strips = ed.sequences
    strip = strips.new_sound(name or os.path.basename(path)[:60], os.path.abspath(path), channel,
                             int(values["frame_start"]))
    if not hasattr(strip, "sound_offset"):  # 4.2: no sub-frame offset, so round to a frame
        values = timeline.strip_settings(file_start, end, first, fps, sub_frame=False)
        setattr(strip, strip_attr(strip, "frame_start"), int(values["frame_start"]))
    else:
        strip.sound_offset = float(values["sound_offset"])
    for key in ("frame_final_start", "frame_final_end"):
        setattr(strip, strip_attr(strip, key), int(values[key]))
    return strip
