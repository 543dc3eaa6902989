"""Time on the timeline: which part of a sound file a strip plays, where a chain lands. No bpy.

A sound strip plays file time (f - frame_start + animation_offset_start) / fps - sound_offset
at scene frame f (fps = render.fps / render.fps_base), between its handles frame_final_start
and frame_final_end. These are the names before 5.1 (content_start, content_trim_start,
left_handle and right_handle since); sequencer.py reads whichever the Blender has. Checked
against Blender's own mixdown (tests/test_blender_audio.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .engine import UDEError


@dataclass(frozen=True)
class StripRange:
    start: float  # seconds into the file
    end: float
    frame: float  # scene frame at which `start` plays (fractional when the file starts mid-frame)


def strip_range(name: str, frame_start: float, frame_final_start: int, frame_final_end: int,
                animation_offset_start: int, animation_offset_end: int, frame_duration: int,
                sound_offset: float, fps: float) -> StripRange:
    if not fps > 0:
        raise UDEError(f"scene frame rate must be positive, got {fps}")

    def file_time(f):
        return (f - frame_start + animation_offset_start) / fps - sound_offset

    start, end = file_time(frame_final_start), file_time(frame_final_end)
    frame = float(frame_final_start)
    if start < 0:  # the strip begins with silence before the file starts
        frame += -start * fps
        start = 0.0
    length = (frame_duration + animation_offset_start + animation_offset_end) / fps
    if length > 0:
        end = min(end, length)
    if end - start < 1e-6:
        raise UDEError(f"sound strip {name!r} plays none of its file")
    return StripRange(start, end, frame)


def strip_settings(start: float, end: float, frame: int, fps: float, sub_frame: bool = True) -> dict:
    """Strip values that play file seconds [start, end) from scene frame `frame` on.

    The whole frames of the start go into the trim (so the strip looks trimmed in the
    sequencer) and the sub-frame remainder into sound_offset, so the sync is exact. Without
    `sub_frame` (4.2's sound strips have no sound_offset) the start rounds to the nearest
    frame instead, half a frame off at most.
    """
    n = math.floor(start * fps + 1e-9) if sub_frame else round(start * fps)
    return {"frame_start": frame - n, "frame_final_start": frame,
            "frame_final_end": frame + max(1, round((end - start) * fps)),
            "sound_offset": n / fps - start if sub_frame else 0.0}


@dataclass
class Placement:
    origin: float  # scene frame at which motion time 0 plays
    first: int  # first and last keyed scene frames
    last: int
    segments: list[tuple[float, float]] = field(default_factory=list)  # scene frames per segment
    warnings: list[str] = field(default_factory=list)

    def frames(self) -> np.ndarray:
        return np.arange(self.first, self.last + 1, dtype=np.float64)

    def times(self, fps: float) -> np.ndarray:
        """Motion time (seconds) of every keyed frame."""
        return (self.frames() - self.origin) / fps


def place_chain(motion_segments, motion_fps: float, num_frames: int, fps: float,
                anchors: list[float | None], default_start: float) -> Placement:
    """Put a chained motion on the timeline.

    anchors[i] is the scene frame where requested segment i must start (a sound strip's
    audible start) or None. The first anchored segment fixes the chain; a later one that
    the chain misses by more than half a frame gets a warning.
    """
    segs = np.zeros((0, 3)) if motion_segments is None else np.asarray(motion_segments, dtype=np.float64).reshape(-1, 3)
    warnings = []
    to_frames = fps / motion_fps
    if any(a is not None for a in anchors) and len(segs) != len(anchors):
        warnings.append(f"the engine returned {len(segs)} segments for {len(anchors)} requested; "
                        "the motion is not aligned to its sound strips")
        anchors = [None] * len(anchors)
    origin = float(default_start)
    for (s, _, _), a in zip(segs, anchors):
        if a is not None:
            origin = a - s * to_frames
            break
    for i, ((s, _, _), a) in enumerate(zip(segs, anchors)):
        expected = origin + s * to_frames
        if a is not None and abs(expected - a) > 0.5:
            warnings.append(f"segment {i + 1} starts at frame {expected:.1f} but its sound strip at "
                            f"{a:.1f}: adjust the segments before it")
    first = math.ceil(origin - 1e-6)
    # Whole frames whose start lies inside the motion's duration (its last pose is held
    # over the final fraction of a frame): 3 s at 24 fps is 72 frames.
    last = max(math.ceil(origin + num_frames * to_frames - 1e-6) - 1, first)
    ranges = [(origin + s * to_frames, origin + e * to_frames) for s, e, _ in segs]
    return Placement(origin, first, last, ranges, warnings)
