"""Every description a clip gets, and `ude data texts`, which writes them into a built set.

A clip's texts come from three places, so that the model meets the words people type:
the label templates (texts.py, a few held out of training), many natural descriptions of
its kind written for this project (phrasings.py, Bandai only: CMU's labels are free text)
and sentences computed from the motion itself (motion_texts.py: speed, direction, turns,
the limb used), which every clip gets. A mirror's texts are its original's with left and
right swapped; a music pairing keeps its clip's texts, and with the build's `--music-texts`
or on held legs gets more (texts.music_pair_texts).

`ude data texts DATASET` recomputes the texts of a built dataset in place (clips.json,
written atomically) from the labels in its clips' tags and their decoded motion, so that
the descriptions can change without converting the motion capture again.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError, atomic_output
from ude_core.motion.motion import swap_left_right
from ude_research.data.convert import dominant_side
from ude_research.data.dataset import dance_tags
from ude_research.data.texts import (SIDE_CONTENT, bandai_texts, cmu_texts, evaluation_prompts, music_pair_texts,
                                     split_texts)

NATURAL_PER_CLIP = 8  # natural descriptions of a Bandai clip's kind
MOTION_PER_CLIP = 3  # sentences computed from the motion
WINDOW_SECONDS = 8.0  # training windows: a longer clip's length is not what a window shows


def describe_clip(source: str, labels: dict, motion, rng: np.random.Generator) -> dict[str, str]:
    """Template id -> text for an original (unmirrored) clip. `labels`: Bandai content and
    style, or CMU's description."""
    from ude_research.data.motion_texts import describe_motion
    from ude_research.data.phrasings import natural_texts

    if source == "bandai":
        content, style = labels["content"], labels["style"]
        side = dominant_side(motion, SIDE_CONTENT[content][0]) if content in SIDE_CONTENT else None
        out = bandai_texts(content, style, rng, side)
        out.update({f"natural_{i}": t for i, t in
                    enumerate(natural_texts(content, style, side, rng, NATURAL_PER_CLIP))})
    else:
        desc = labels.get("description") or ""
        out = cmu_texts(desc) if desc else {"cmu_person": "a person moves"}
    durations = motion.seconds <= WINDOW_SECONDS
    out.update({f"motion_{i}": t for i, t in enumerate(describe_motion(motion, rng, MOTION_PER_CLIP, durations))})
    return out


def clip_rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def mirrored_texts(by_template: dict[str, str]) -> dict[str, str]:
    return {k: swap_left_right(v) for k, v in by_template.items()}


def retext_dataset(root: Path, seed: int = 0, log=print) -> dict:
    """Recompute every clip's texts in the dataset folder `root`; returns counts."""
    from ude_core.motion.features import decode

    meta_file = root / "clips.json"
    if not meta_file.is_file():
        raise UDEError(f"{root}: not a dataset folder (no clips.json)")
    meta = json.loads(meta_file.read_text())
    motion = np.load(root / "motion.npy", mmap_mode="r")
    frame_repr = meta.get("frame_repr", "rot6d")
    clips = meta["clips"]
    by_name = {c["name"]: c for c in clips}
    music_texts = meta.get("info", {}).get("music", {}).get("music_texts", False)
    avoid = evaluation_prompts()
    tables: dict[str, dict[str, str]] = {}
    for c in clips:  # originals first: mirrors and music pairings copy theirs
        tags = c.get("tags", {})
        if tags.get("mirrored") or "paired_from" in tags or c["source"] not in ("bandai", "cmu"):
            continue
        m = decode(np.asarray(motion[c["start"]:c["start"] + c["length"]]), frame_repr)
        labels = {"content": tags.get("content"), "style": tags.get("style"),
                  "description": tags.get("description")}
        tables[c["name"]] = describe_clip(c["source"], labels, m, clip_rng(seed, c["name"]))
    changed = 0
    for c in clips:
        tags = c.get("tags", {})
        base = by_name.get(tags.get("paired_from"), c)
        base_tags = base.get("tags", {})
        original = base_tags.get("original", base["name"])
        if original not in tables:
            continue
        table = tables[original]
        if base_tags.get("mirrored"):
            table = mirrored_texts(table)
        texts, held = split_texts(table, c["split"])
        if "paired_from" in tags and (music_texts or tags.get("legs_held")):
            texts = music_pair_texts(texts, dance_tags(tags), c["name"], avoid, bool(tags.get("legs_held")))
        if held:
            tags["heldout_texts"] = held
        else:
            tags.pop("heldout_texts", None)
        changed += texts != c["texts"]
        c["texts"], c["tags"] = texts, tags
    with atomic_output(meta_file) as tmp:
        tmp.write_text(json.dumps(meta, indent=1))
    counts = {"clips": len(clips), "changed": changed, "originals": len(tables),
              "texts": sum(len(c["texts"]) for c in clips),
              "distinct_texts": len({t for c in clips for t in c["texts"]})}
    log(f"{root}: texts of {changed} of {len(clips)} clips rewritten ({counts['distinct_texts']} distinct texts)")
    return counts


def add_texts_parser(sub) -> None:
    t = sub.add_parser("texts", help="recompute the descriptions of a built dataset in place")
    t.add_argument("data", help="dataset folder written by `ude data build`")
    t.add_argument("--seed", type=int, default=0, help="the build's seed (default 0)")
    t.set_defaults(func=lambda a: retext_dataset(Path(a.data), a.seed) and 0)
