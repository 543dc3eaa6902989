"""Takes: the variations of one generation and what More Takes and Regenerate need. No bpy.

Each take's action carries the request that made it as JSON (the custom property
`ude_request`): the segments, the options, where the chain sits on the timeline. So More
Takes and Regenerate Segment work the same after the .blend is saved and reopened, even if
the panel's segments were edited since.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace

from .engine import Options, Segment, UDEError

REQUEST_FORMAT = 1
_SEGMENT_FIELDS = {f.name for f in fields(Segment)}
_OPTION_FIELDS = {f.name for f in fields(Options)}


@dataclass(frozen=True)
class StoredRequest:
    """What a take was generated from, as kept on its action."""

    segments: tuple[Segment, ...]
    options: Options
    anchors: tuple[float | None, ...]
    labels: tuple[str, ...]
    start_frame: float = 1.0
    in_place: bool = False
    scale_root: bool = True
    nla: bool = False
    frame_range: bool = True


def dump_request(r: StoredRequest) -> str:
    doc = {"format": REQUEST_FORMAT, "segments": [asdict(s) for s in r.segments], "options": asdict(r.options),
           "anchors": list(r.anchors), "labels": list(r.labels), "start_frame": r.start_frame,
           "in_place": r.in_place, "scale_root": r.scale_root, "nla": r.nla, "frame_range": r.frame_range}
    return json.dumps(doc, sort_keys=True)


def load_request(text: str, where: str = "the take") -> StoredRequest:
    """The request back from its JSON; fields this engine does not know are dropped (a file
    from a newer add-on), and the result is validated as a fresh one would be."""
    try:
        doc = json.loads(text)
        segments = tuple(Segment(**{k: v for k, v in s.items() if k in _SEGMENT_FIELDS}) for s in doc["segments"])
        options = Options(**{k: v for k, v in doc["options"].items() if k in _OPTION_FIELDS})
        anchors = tuple(None if a is None else float(a) for a in doc["anchors"])
        labels = tuple(str(x) for x in doc["labels"])
        stored = StoredRequest(segments, options, anchors, labels, float(doc["start_frame"]),
                               bool(doc["in_place"]), bool(doc["scale_root"]), bool(doc["nla"]),
                               bool(doc["frame_range"]))
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise UDEError(f"{where}: its stored request cannot be read ({type(e).__name__}: {e})") from None
    if not (len(segments) == len(anchors) == len(labels)) or not segments:
        raise UDEError(f"{where}: its stored request is incomplete")
    for i, seg in enumerate(segments):
        seg.validate(f"{where}: segment {i + 1}")
    options.validate()
    return stored


def take_name(base: str, number: int, single: bool) -> str:
    """"UDE prompt" for a lone first take, "UDE prompt vN" otherwise."""
    return base if single and number == 1 else f"{base} v{number}"


def first_change(old: tuple[Segment, ...], new: tuple[Segment, ...]) -> int | None:
    """The index of the first segment that differs between two chains (None: the same).
    A segment's own seed does not count: the panel's segments carry none, a regenerated
    take's segment its new one."""
    for i, (a, b) in enumerate(zip(old, new)):
        if replace(a, seed=None) != replace(b, seed=None):
            return i
    return None if len(old) == len(new) else min(len(old), len(new))


def regenerate_chain(stored: StoredRequest, panel: tuple[tuple, tuple, tuple], index: int):
    """(segments, anchors, labels) for regenerating segment `index` of a take: the take's
    own before it (their motion is kept, so they must be what made it) and the panel's
    from it on (an edited prompt or strip range). The panel's earlier segments must still
    be the take's; a panel without segment `index` leaves the take's."""
    segments, anchors, labels = panel
    if not 0 <= index < len(stored.segments):
        raise UDEError(f"segment {index + 1}: the take has {len(stored.segments)} segment(s)")
    if len(segments) <= index:
        return stored.segments, stored.anchors, stored.labels
    changed = first_change(stored.segments[:index], tuple(segments[:index]))
    if changed is not None:
        raise UDEError(f"segment {changed + 1} was edited since this take was made: regenerate from "
                       f"segment {changed + 1}, or generate anew")
    return (stored.segments[:index] + tuple(segments[index:]), stored.anchors[:index] + tuple(anchors[index:]),
            stored.labels[:index] + tuple(labels[index:]))


def boundary_frame(segments: list[tuple[float, float]], index: int) -> float:
    """The first whole scene frame of segment `index` (keys before it are kept)."""
    if not 0 <= index < len(segments):
        raise UDEError(f"segment {index + 1}: the motion has {len(segments)} segment(s)")
    return float(math.ceil(segments[index][0] - 1e-6))


def seeded(segments: tuple[Segment, ...], index: int, seed: int) -> tuple[Segment, ...]:
    """The chain with segment `index` drawn from `seed` (what a regenerated take was made of)."""
    return segments[:index] + (replace(segments[index], seed=int(seed)),) + segments[index + 1:]


def with_seed(options: Options, seed: int, samples: int = 1) -> Options:
    return replace(options, seed=int(seed), samples=int(samples)).validate()
