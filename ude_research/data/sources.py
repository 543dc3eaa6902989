"""Where the motion archives are, and the clips in them: Bandai Namco and CMU BVH files with their labels."""

from __future__ import annotations

import csv
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from ude_core.errors import UDEError
from ude_research.data.texts import BANDAI_CONTENT, BANDAI_STYLE

BANDAI_ARCHIVE = "bandai-namco-motion.tar.xz"
CMU_ARCHIVE = "cmu-mocap-subset.tar.xz"

BANDAI_LICENCE = {
    "name": "Bandai Namco Research Motion Dataset 1 and 2",
    "licence": "CC BY-NC 4.0",
    "attribution": ("Kobayashi et al., \"Motion Capture Dataset for Practical Use of AI-based Motion "
                    "Editing and Stylization\", arXiv:2306.08861; (c) 2022 Bandai Namco Research Inc."),
    "url": "https://github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset",
}
CMU_LICENCE = {
    "name": "CMU Graphics Lab Motion Capture Database (subset; przestr and iclone BVH conversions)",
    "licence": "free for research and commercial use; the data itself may not be resold",
    "attribution": ("The data used in this project was obtained from mocap.cs.cmu.edu. "
                    "The database was created with funding from NSF EIA-0196217."),
    "url": "http://mocap.cs.cmu.edu",
}

# --- finding the sources ----------------------------------------------------------------

@dataclass
class SourceClip:
    name: str  # e.g. "bandai2_walk_normal_001", "cmu_05_02"
    source: str  # "bandai" or "cmu"
    path: str
    labels: dict = field(default_factory=dict)
    fps: float | None = None  # overrides the BVH's Frame Time
    drop_first: bool = False  # the T-pose both CMU conversions prepend


def _find_dirs(root: Path, name_re: str, depth: int = 4) -> list[Path]:
    out, level = [], [root]
    for _ in range(depth):
        nxt = []
        for d in level:
            try:
                kids = sorted(p for p in d.iterdir() if p.is_dir())
            except OSError:
                continue
            for k in kids:
                (out if re.fullmatch(name_re, k.name) else nxt).append(k)
        level = nxt
    return out


def _extract(archive: Path, scratch: Path, log) -> None:
    log(f"extracting {archive.name} into {scratch} ...")
    scratch.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["tar", "-xJf", str(archive), "-C", str(scratch)], capture_output=True, text=True)
    if r.returncode != 0:
        raise UDEError(f"{archive}: tar failed ({(r.stderr or '').strip().splitlines()[-1:] or r.returncode})")


def locate_sources(source: Path, scratch: Path, log=print) -> dict[str, list[Path]]:
    """Folders holding the data: {"bandai": [set dirs], "przestr": [...], "iclone": [...]};
    archives in `source` are extracted into `scratch` when no extracted copy is found."""
    source = Path(source)
    if not source.is_dir():
        raise UDEError(f"{source}: source folder does not exist")

    def find(root):
        return {"bandai": [d for d in _find_dirs(root, r"Bandai-Namco-Research-Motiondataset-\d+") if (d / "data").is_dir()],
                "przestr": [d for d in _find_dirs(root, "przestr") if (d / "data").is_dir()],
                "iclone": [d for d in _find_dirs(root, "iclone") if (d / "All_BVH").is_dir()]}

    found = find(source)
    for key, archive in (("bandai", BANDAI_ARCHIVE), ("cmu", CMU_ARCHIVE)):
        keys = ["bandai"] if key == "bandai" else ["przestr", "iclone"]
        if any(found[k] for k in keys) or not (source / archive).is_file():
            continue
        there = find(scratch) if scratch.is_dir() else {k: [] for k in found}
        if not any(there[k] for k in keys):
            _extract(source / archive, scratch, log)
            there = find(scratch)
        else:
            log(f"using the already extracted copy of {archive} in {scratch}")
        for k in keys:
            found[k] = there[k]
    if not any(found.values()):
        raise UDEError(f"{source}: no Bandai Namco or CMU data found (neither {BANDAI_ARCHIVE}, "
                       f"{CMU_ARCHIVE} nor their extracted folders)")
    return found


def _read_cmu_csv(iclone_dirs: list[Path]) -> dict[tuple[int, int], dict]:
    rows = {}
    for d in iclone_dirs:
        path = d / "CMU data.csv"
        if not path.is_file():
            continue
        with open(path, newline="", encoding="utf-8", errors="replace") as f:
            for r in csv.DictReader(f):
                try:
                    key = (int(r["Subject"]), int(r["Trial #"]))
                except (KeyError, TypeError, ValueError):
                    continue
                rows[key] = {"description": (r.get("Motion Description") or "").strip(),
                             "framerate": _num(r.get("framerate")), "frames60": _num(r.get("Frames 60fps"))}
    return rows


def _num(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def cmu_fps(row: dict | None, frames: int | None, frame_time_fps: float) -> float:
    """The true frame rate of a CMU file. The CSV's `framerate` is the capture rate;
    the iclone conversion resampled trials to 60 fps (its frame count is the CSV's
    'Frames 60fps'), the przestr files are at the capture rate whatever Frame Time says."""
    if not row or not row.get("framerate"):
        return frame_time_fps
    if row.get("frames60") and frames is not None and abs(frames - row["frames60"]) <= 2:
        return 60.0
    return float(row["framerate"])


def list_clips(found: dict[str, list[Path]]) -> tuple[list[SourceClip], list[str]]:
    """Every clip to convert, and notes about files that are skipped before conversion."""
    clips, notes = [], []
    for d in found["bandai"]:
        n = re.search(r"(\d+)$", d.name).group(1)
        for p in sorted((d / "data").glob("*.bvh")):
            m = re.fullmatch(r"dataset-\d+_(.+)_([a-z-]+)_(\d+)", p.stem)
            if not m or m.group(1) not in BANDAI_CONTENT or m.group(2) not in BANDAI_STYLE:
                notes.append(f"{p.name}: file name does not follow dataset-N_content_style_id; skipped")
                continue
            content, style, ident = m.groups()
            clips.append(SourceClip(f"bandai{n}_{content}_{style}_{ident}", "bandai", str(p),
                                    {"set": int(n), "content": content, "style": style}))
    rows = _read_cmu_csv(found["iclone"])
    for kind, dirs in (("przestr", found["przestr"]), ("iclone", found["iclone"])):
        for d in dirs:
            pattern = "data/*/*.bvh" if kind == "przestr" else "All_BVH/subjects/*/*.bvh"
            for p in sorted(d.glob(pattern)):
                m = re.fullmatch(r"0*(\d+)_0*(\d+)", p.stem)
                if not m:
                    notes.append(f"{p.name}: not a subject_trial file name; skipped")
                    continue
                s, t = int(m.group(1)), int(m.group(2))
                row = rows.get((s, t))
                if row is None:
                    notes.append(f"{p.name}: no row in CMU data.csv; the file's frame rate and a generic text are used")
                labels = {"subject": s, "trial": t, "conversion": kind,
                          "description": row["description"] if row else ""}
                labels["csv"] = row  # for the frame rate (convert_clip)
                # both conversions put a T-pose in frame 0, before the capture starts
                clips.append(SourceClip(f"cmu_{s:02d}_{t:02d}", "cmu", str(p), labels, drop_first=True))
    return clips, notes
