"""The plan of a chain of segments, made before any token is drawn.

Each segment gets its seed, its length in output frames and in model tokens, and for music
the range of the file it follows, its features and its beat sync. `UDEPipeline.generate`
draws and decodes the plan; `UDEPipeline.regenerate` keeps the plans of the segments before
the one it draws again and plans the rest after them.

Beat joins (`Options.beat_joins`, on by default). Where a text segment meets a music
segment, their join moves onto the nearest beat of the music within half a beat:

- text, then music: the music's range starts at the beat nearest its asked start (found
  in the few seconds around it), and the text grows or shrinks by as much;
- music, then text: the music's range ends at the beat nearest the end of its motion
  (up to `JOIN_MARGIN` s of the file past the asked end is read to find one), and the
  text after it shrinks or grows by as much.

Every later segment keeps its place on the timeline, and music keeps its own time: the
music's audio still plays under the motion where it did. Lengths move in whole frames
(0.05 s at 20 fps): a text segment then draws the nearest whole number of tokens (one per
4 frames) and its motion is played in exactly its frames, a change of speed of at most 2
frames over its length; music takes its frames the same way, or through beat sync. A join
that finds no beat within half a beat (too few beats, or the file ends), or that would
leave either segment shorter than one token, stays where it was.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from ..errors import UDEError
from ..post import beatsync
from .job import Options, Segment, segment_seed

JOIN_MARGIN = 1.0  # seconds of music read past an asked end: room for a beat half a beat after it
PROBE_BEFORE, PROBE_AFTER = 2.0, 4.0  # seconds around a music start searched for its beats
EDGE = 0.3  # seconds: a beat this near the end of the audio read is the tracker's guess, not the music's

FeaturesFn = Callable[..., np.ndarray]  # (segment, refuse_silence=True) -> (N, 438) of its range, 60 fps
DurationFn = Callable[[str], "float | None"]  # seconds in an audio file, None where unknown


@dataclass(eq=False)
class SegmentPlan:
    """What one segment becomes: all a chain needs to draw its tokens and decode them."""

    segment: Segment  # as asked
    seed: int
    frames: int  # output frames
    tokens: int  # model tokens
    start: float = 0.0  # music: the range used, in seconds into the file (after beat joins)
    end: float = 0.0
    raw: np.ndarray | None = None  # music: the features the model hears (stretched by beat sync)
    sync: beatsync.SyncPlan | None = None
    shift_end: int = 0  # frames the beat join moved this segment's end (and the next one's start) by


def text_frames(seg: Segment, config) -> int:
    """A text segment's frames before any beat join: its seconds in whole tokens."""
    return max(1, round(seg.seconds * config.fps / config.downsample)) * config.downsample


def plan_chain(segments: Sequence[Segment], options: Options, config, features: FeaturesFn,
               duration: DurationFn, fixed: Sequence[SegmentPlan] = ()) -> list[SegmentPlan]:
    """Plans for `segments` (validated), the first len(fixed) of them taken from `fixed`."""
    d = config.downsample
    plans = list(fixed)
    for i in range(len(plans), len(segments)):
        seg = segments[i]
        seed = seg.seed if seg.seed is not None else segment_seed(options.seed, i)
        moved = plans[-1].shift_end if plans else 0  # the join before this segment moved its start
        after = segments[i + 1] if i + 1 < len(segments) else None
        join = options.beat_joins and after is not None and (after.kind == "audio") != (seg.kind == "audio")
        if seg.kind == "text":
            frames = max(d, text_frames(seg, config) - moved)
            shift = _start_join(after, features, config) if join else 0
            if frames + shift < d:
                shift = 0
            frames += shift
            plans.append(SegmentPlan(seg, seed, frames, max(1, round(frames / d)), shift_end=shift))
        else:
            plans.append(_audio_plan(seg, seed, moved, options, config, features, duration,
                                     after if join else None))
    return plans


def _audio_plan(seg: Segment, seed: int, moved: int, options: Options, config, features: FeaturesFn,
                duration: DurationFn, text_after: Segment | None) -> SegmentPlan:
    from ..conditions.audio import music_beats

    fps, d, per, afps = config.fps, config.downsample, config.audio_per_token, config.audio_fps
    asked = seg.start or 0.0
    start = max(0.0, asked + moved / fps)
    moved = int(round((start - asked) * fps))
    read_end = seg.end
    if text_after is not None and seg.end is not None and (length := duration(seg.path)) is not None:
        read_end = min(length, seg.end + JOIN_MARGIN)
    raw = features(replace(seg, start=start, end=read_end))
    rows = len(raw) if read_end == seg.end else min(len(raw), 1 + int(round((seg.end - start) * afps)))
    # The asked range's length in whole tokens, as the model reads music; a join moves its
    # ends, never the music's place on the timeline.
    nominal = (rows + int(round(moved * afps / fps))) // per * d
    frames = max(d, nominal - moved)
    if text_after is not None:
        beats = music_beats(raw) / afps
        shift = _nearest_beat(beats, frames / fps, fps, low=d / fps, high=(len(raw) - 1) / afps - EDGE)
        if text_frames(text_after, config) - shift < d:
            shift = 0
    else:
        shift = 0
    frames += shift
    if frames != rows // per * d:  # whole tokens covering the joined length
        rows = min(len(raw), -(-frames // d) * per)
    raw = raw[:rows]
    sync = None
    if options.beat_sync:
        sync = beatsync.plan(music_beats(raw) / afps, config.beat_sync_bpm)
    if sync is not None:
        raw = beatsync.stretch_features(raw, sync.scale)
    return SegmentPlan(seg, seed, frames, raw.shape[0] // per, start=start, end=start + frames / fps,
                       raw=raw, sync=sync, shift_end=shift)


def _start_join(music: Segment, features: FeaturesFn, config) -> int:
    """Frames to move a music segment's start by to put it on its nearest beat (0: none near)."""
    from ..conditions.audio import music_beats

    start = music.start or 0.0
    first = max(0.0, start - PROBE_BEFORE)
    last = start + PROBE_AFTER if music.end is None else min(music.end, start + PROBE_AFTER)
    try:  # a few seconds around the start: cheap, and it sees the beats just before it
        probe = features(replace(music, start=first, end=last), refuse_silence=False)
    except UDEError:  # a bad range or file: the music's own read reports it
        return 0
    beats = music_beats(probe) / config.audio_fps + first - start  # seconds from the music's start
    length = (last - start) - max(EDGE, config.downsample / config.fps)  # the music keeps one token at least
    return _nearest_beat(beats, 0.0, config.fps, low=first - start, high=length)


def _nearest_beat(beats: np.ndarray, at: float, fps: float, low: float, high: float) -> int:
    """Frames from `at` to the nearest of `beats` within half a beat interval and inside
    [low, high] (seconds); 0 when there is none or the beats are too few to say."""
    beats = np.sort(np.asarray(beats, dtype=np.float64))
    if len(beats) < 2:
        return 0
    half = 0.5 * float(np.median(np.diff(beats)))
    near = beats[(np.abs(beats - at) <= half) & (beats >= low) & (beats <= high)]
    if not len(near):
        return 0
    return int(round(near[np.argmin(np.abs(near - at))] * fps - at * fps))
