"""What made a take, as custom properties: flat values to read at a glance, and the whole
record as JSON. No bpy.

The engine gives each Motion its record (`motion.provenance`: the model, its licence, the
engine's version, every segment with its seed, the options); the add-on adds its own part
(the rig, the bone mapping, where the motion sits on the timeline). Flat values are what
exporters keep: FBX writes an object's string, integer and float properties (not an
action's), glTF any JSON value of objects and actions as `extras`; so the armature object
carries the flat values and the record of the take it plays (apply.show_provenance).
"""

from __future__ import annotations

import json
from dataclasses import asdict

from .engine import core

PREFIX = "ude_"
RECORD = "ude_provenance"
MAX_SEGMENT_KEYS = 32  # ude_segment_1.. for the first segments; all of them are in the JSON
# The flat keys every take carries: (name, where in the engine's record), first found wins.
_FLAT = (("model", ("model", "name")), ("model_version", ("model", "version")),
         ("licence", ("model", "licence")), ("engine", ("engine", "version")), ("seed", ("options", "seed")),
         ("decoder", ("options", "decoder")), ("steps", ("resolved", "steps")), ("steps", ("options", "steps")),
         ("take", ("take",)), ("regenerated", ("regenerated",)), ("source", ("source", "path")),
         ("source", ("blender", "source")))
# Every key flat() may write: what a newer take replaces on the object.
KEYS = frozenset({PREFIX + name for name, _ in _FLAT} | {PREFIX + "segments", RECORD}
                 | {f"{PREFIX}segment_{i}" for i in range(1, MAX_SEGMENT_KEYS + 1)})


def _get(doc, path):
    for key in path:
        if not isinstance(doc, dict) or key not in doc:
            return None
        doc = doc[key]
    return doc


def describe_segment(seg: dict) -> str:
    """One line for a segment of the record: "text: a person waves (4 s, seed 12)"."""
    if seg.get("kind") == "audio":
        what = f"audio: {seg.get('file') or seg.get('path', '?')} {seg.get('start', 0):g}-{seg.get('end', 0):g} s"
        if seg.get("prompt"):
            what += f" ({seg['prompt']})"
    else:
        what = f"{seg.get('kind', '?')}: {seg.get('prompt', '')}"
    more = [f"{seg['seconds']:g} s" if isinstance(seg.get("seconds"), (int, float)) else "",
            f"seed {seg['seed']}" if "seed" in seg else ""]
    more = [m for m in more if m]
    return f"{what} ({', '.join(more)})" if more else what


def record(engine_record: dict | None, segments, options, addon: dict) -> dict:
    """The engine's record, or where it gives none (a motion file without one) the engine's
    version and the request or the file, with the add-on's own part under "blender"."""
    if engine_record:
        doc = dict(engine_record)
    else:
        doc = {"engine": {"name": "ude_core", "version": core.__version__}}
        if not addon.get("source"):
            doc.update(segments=[asdict(s) for s in segments], options=asdict(options))
    doc["blender"] = dict(addon)
    return doc


def flat(doc: dict) -> dict[str, str | int | float]:
    """ude_model, ude_model_version, ude_licence, ude_engine, ude_seed, ude_decoder,
    ude_steps, ude_take (where known), ude_segments (how many), ude_segment_N (one line
    each) and ude_provenance (the whole record as JSON)."""
    out: dict[str, str | int | float] = {}
    for name, path in _FLAT:
        value = _get(doc, path)
        if value is None or value == "" or PREFIX + name in out:
            continue
        if isinstance(value, bool):
            value = int(value)
        if isinstance(value, (str, int, float)):
            out[PREFIX + name] = value if not isinstance(value, int) or abs(value) < 2 ** 31 else str(value)
    segments = doc.get("segments")
    if isinstance(segments, list):
        out[PREFIX + "segments"] = len(segments)
        for i, seg in enumerate(segments[:MAX_SEGMENT_KEYS]):
            if isinstance(seg, dict):
                out[f"{PREFIX}segment_{i + 1}"] = describe_segment(seg)
    out[RECORD] = json.dumps(doc, sort_keys=True, default=str)
    return out
