"""Train / val / test splits by clip, stratified by content, stable across rebuilds."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError
from ude_research.data.sources import SourceClip

FRACTIONS = {"train": 0.85, "val": 0.075, "test": 0.075}


def stratum(spec: SourceClip) -> str:
    if spec.source == "bandai":
        return f"bandai:{spec.labels['content']}"
    d = (spec.labels.get("description") or "").lower()
    for word, key in (("dance", "dance"), ("walk", "walk"), ("run", "run"), ("jog", "run"), ("jump", "jump"),
                      ("basketball", "basketball"), ("playground", "playground")):
        if word in d:
            return f"cmu:{key}"
    return "cmu:other"


def assign_splits(strata: dict[str, str], seed: int, existing: dict[str, str] | None = None) -> dict[str, str]:
    """Clip name -> split, 85/7.5/7.5 within each stratum, deterministic by seed.
    Names found in `existing` keep their split."""
    by: dict[str, list[str]] = {}
    for name, s in strata.items():
        by.setdefault(s, []).append(name)
    out = {}
    for s, names in sorted(by.items()):
        names = sorted(names)
        rng = np.random.default_rng([seed, zlib.crc32(s.encode())])
        order = [names[i] for i in rng.permutation(len(names))]
        n = len(order)
        n_val = int(np.floor(n * FRACTIONS["val"] + 0.5)) if n >= 4 else 0
        n_test = int(np.floor(n * FRACTIONS["test"] + 0.5)) if n >= 4 else 0
        for i, name in enumerate(order):
            out[name] = "val" if i < n_val else "test" if i < n_val + n_test else "train"
    if existing:
        for name in out:
            if name in existing:
                out[name] = existing[name]
    return out


def read_existing_splits(out: Path) -> dict[str, str] | None:
    path = Path(out) / "splits.json"
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        return {name: split for split, names in doc.items() if split in FRACTIONS for name in names}
    except (ValueError, AttributeError, TypeError) as e:
        raise UDEError(f"{path}: not a readable splits file ({e}); move it away to make a new split") from None
