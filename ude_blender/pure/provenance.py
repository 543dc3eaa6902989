"""What made a take, as custom properties: flat values to read at a glance, and the whole
record as JSON. No bpy.

The engine gives each Motion its record (`motion.provenance`: the model, its licence, the
engine's version, every segment with its seed, the options); the add-on adds its own part
(the rig, the bone mapping, where the motion sits on the timeline). Flat values are what
exporters keep: FBX writes an object's string, integer and float properties, glTF writes
any JSON value as `extras`. Long lists (the tokens) stay in the .blend only.
"""

from __future__ import annotations

import json
from dataclasses import asdict

from .engine import core

PREFIX = "ude_"
RECORD = "ude_provenance"
# The flat keys every take carries, from the record's top level and its "model" entry.
_FLAT = (("model", ("model", "name")), ("model_version", ("model", "version")),
         ("licence", ("model", "licence")), ("licence", ("licence",)), ("engine", ("engine", "version")),
         ("engine", ("engine_version",)), ("seed", ("seed",)), ("decoder", ("options", "decoder")),
         ("steps", ("options", "steps")))

# Every key flat() may write: what a newer take replaces on the object.
KEYS = frozenset({PREFIX + name for name, _ in _FLAT} | {PREFIX + "segments", RECORD})


def _get(doc, path):
    for key in path:
        if not isinstance(doc, dict) or key not in doc:
            return None
        doc = doc[key]
    return doc


def record(engine_record: dict | None, segments, options, addon: dict) -> dict:
    """The engine's record, or where it gives none (a motion file without one) the engine's
    version and the request or the file, with the add-on's own part under "blender"."""
    if engine_record:
        doc = dict(engine_record)
    elif addon.get("source"):
        doc = {"engine": {"version": getattr(core, "__version__", "")}, "source": addon["source"]}
    else:
        doc = {"engine": {"version": getattr(core, "__version__", "")}, "segments": [asdict(s) for s in segments],
               "options": asdict(options), "seed": options.seed}
    doc["blender"] = dict(addon)
    return doc


def flat(doc: dict) -> dict[str, str | int | float]:
    """ude_model, ude_model_version, ude_licence, ude_engine, ude_seed, ude_decoder,
    ude_steps (where known), ude_segments (how many) and ude_provenance (the JSON)."""
    out: dict[str, str | int | float] = {}
    for name, path in _FLAT:
        value = _get(doc, path)
        if value is None or PREFIX + name in out:
            continue
        if isinstance(value, bool):
            value = int(value)
        if isinstance(value, (str, int, float)):
            out[PREFIX + name] = value
    if isinstance(doc.get("segments"), list):
        out[PREFIX + "segments"] = len(doc["segments"])
    out[RECORD] = json.dumps(doc, sort_keys=True, default=str)
    return out
