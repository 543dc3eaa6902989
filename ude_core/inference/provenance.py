"""What made a motion: the record every generated Motion carries (`Motion.provenance`).

The record is plain JSON (no nulls: what is not set is left out, so Blender can keep it as
custom properties): the engine's version, the model (name, a hash of its files, the
licence of its weights), the options, and per segment what it asked for (prompt, or the
music file and range), the range and frames it got after beat joins, its tokens and its
seed. `ude generate` writes it into the `.npz` and, for a `.bvh`, beside it as `NAME.json`;
the add-on keeps it on the action. `segments_from_provenance` reads the segments and
options back, which is what `regenerate` needs besides the tokens.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, fields
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

from ..errors import UDEError, atomic_output
from .job import Options, Segment

FORMAT = "ude-provenance"
FORMAT_VERSION = 1
UNKNOWN_LICENCE = "unknown (see the model card)"
_LICENCE_RES = (  # the model card's own statement first, then any Creative Commons name in it
    re.compile(r"licen[cs]e of the weights:?\**\s*([^\n*—;]+?)\s*(?:—|\*|;|$)", re.IGNORECASE | re.MULTILINE),
    re.compile(r"\b(CC[ -]BY(?:-[A-Z]{2})*(?:[ -]\d\.\d)?|CC0(?:[ -]1\.0)?)\b"),
)


def engine_version() -> str:
    from .. import __version__

    return __version__


def model_licence(card: str) -> str:
    """The weights' licence as the model card states it ("CC BY-NC 4.0" for the built-in model)."""
    for pattern in _LICENCE_RES:
        match = pattern.search(card or "")
        if match:
            return match.group(1).strip()
    return UNKNOWN_LICENCE


def model_info(bundle) -> dict:
    """Name, configuration, version (sha256 of the bundle's config and weight files, first 16
    hex digits) and licence of a loaded bundle."""
    path = Path(bundle.path) if getattr(bundle, "path", None) else None
    digest = hashlib.sha256()
    if path is not None:
        names = ["config.json", "stats.safetensors"] + [f"{m}.safetensors" for m in sorted(bundle.modules)]
        for name in names:
            file = path / name
            if file.is_file():
                digest.update(name.encode())
                with open(file, "rb") as f:
                    for block in iter(lambda: f.read(1 << 20), b""):
                        digest.update(block)
    info = {"name": path.name if path is not None else bundle.config.name, "config": bundle.config.name,
            "version": "sha256:" + digest.hexdigest()[:16], "licence": model_licence(bundle.card)}
    if path is not None:
        info["path"] = str(path.resolve())
    return info


def provenance_record(model: dict, plans: Sequence, options: Options, take: int, *, fps: float,
                      resolved: dict | None = None, regenerated: int | None = None,
                      created: str | None = None) -> dict:
    """The record of one take: `plans` are the chain's SegmentPlans (inference/chain.py),
    `take` which of options.samples it is, `resolved` the model's values of options left to
    it (top_k, steps, audio_hop), `regenerated` the segment drawn again, if any."""
    segments, first = [], 0
    for plan in plans:
        seg = plan.segment
        entry = {"kind": seg.kind, "seed": int(plan.seed), "frames": [first, first + plan.frames],
                 "seconds": round(plan.frames / fps, 6), "tokens": int(plan.tokens)}
        if seg.prompt:
            entry["prompt"] = seg.prompt
        if seg.kind == "text":
            entry["asked_seconds"] = seg.seconds
        else:
            entry.update(file=Path(seg.path).name, path=str(Path(seg.path).resolve()),
                         start=round(plan.start, 6), end=round(plan.end, 6))
            for name in ("start", "end"):
                if getattr(seg, name) is not None:
                    entry[f"asked_{name}"] = getattr(seg, name)
        segments.append(entry)
        first += plan.frames
    record = {"format": FORMAT, "format_version": FORMAT_VERSION,
              "engine": {"name": "ude_core", "version": engine_version()},
              "model": dict(model), "options": _no_nulls(asdict(options)), "take": int(take),
              "segments": segments,
              "created": created or datetime.now(timezone.utc).isoformat(timespec="seconds")}
    if resolved:
        record["resolved"] = _no_nulls(dict(resolved))
    if regenerated is not None:
        record["regenerated"] = int(regenerated)
    return record


def _no_nulls(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


def to_json(record: dict) -> str:
    return json.dumps(record, indent=2, ensure_ascii=False) + "\n"


def write_sidecar(path: str | Path, record: dict) -> Path:
    """Write `record` as JSON beside a motion file: NAME.bvh -> NAME.json (atomically)."""
    out = Path(path).with_suffix(".json")
    with atomic_output(out) as tmp:
        tmp.write_text(to_json(record), encoding="utf-8")
    return out


def segments_from_provenance(record: dict, where: str = "provenance") -> tuple[list[Segment], Options, int]:
    """The segments (as asked, each with its seed), options and take of a record."""
    from .job import _options, _segment

    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise UDEError(f"{where}: not a UDE provenance record")
    if record.get("format_version") != FORMAT_VERSION:
        raise UDEError(f"{where}: provenance version {record.get('format_version')!r} is not supported "
                       f"(this version reads {FORMAT_VERSION})")
    raw_segments, raw_options = record.get("segments"), record.get("options")
    if not isinstance(raw_segments, list) or not raw_segments or not isinstance(raw_options, dict):
        raise UDEError(f"{where}: has no segments or no options")
    segments = []
    for i, raw in enumerate(raw_segments):
        if not isinstance(raw, dict):
            raise UDEError(f"{where}: segments[{i}] is not a table")
        asked = {"kind": raw.get("kind"), "prompt": raw.get("prompt"), "seed": raw.get("seed"),
                 "seconds": raw.get("asked_seconds"), "path": raw.get("path"),
                 "start": raw.get("asked_start"), "end": raw.get("asked_end")}
        segments.append(_segment(_no_nulls(asked), f"{where}: segments[{i}]", Path.cwd()))
    options = _options({k: v for k, v in raw_options.items() if k in {f.name for f in fields(Options)}},
                       Options(), f"{where}: options")
    take = record.get("take", 0)
    if isinstance(take, bool) or not isinstance(take, int) or not 0 <= take < options.samples:
        raise UDEError(f"{where}: take {take!r} is not one of its {options.samples} samples")
    return segments, options, take
