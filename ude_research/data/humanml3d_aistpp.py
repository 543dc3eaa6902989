"""Loaders for the public datasets the paper trains on: HumanML3D (text) and AIST++ (music).

Neither dataset can be shipped or downloaded here; these loaders follow the published
file layouts and turn a local copy into a dataset folder (`MotionDataset.save`).

HumanML3D (20 fps, Y up):
- `texts/ID.txt`: one caption per line, `caption#tokens#start#end`; start = end = 0
  means the whole clip, otherwise the caption covers [start, end] seconds (such
  captions become clips of their own, as HumanML3D's own loader does).
- `new_joints/ID.npy`: (T, 22, 3) joint positions; used here to check clip lengths.
- SMPL poses, in the AMASS npz layout (`poses` (T, 156) SMPL-H or (T, 72) SMPL,
  `trans` (T, 3), `mocap_framerate`; Z up): either one `ID.npz` per clip in a folder
  (`smpl_dir`), or the AMASS tree plus HumanML3D's `index.csv` (source_path,
  start_frame, end_frame, new_name; frames counted at 20 fps). `M`-prefixed ids are
  HumanML3D's mirrors and are made here with `Motion.mirror`. HumanML3D's own script
  also drops the first second or few of some AMASS subsets before cropping; that is
  not repeated here, so through index.csv those subsets' crops can start early (the
  length check against new_joints still holds). Per-clip npz files avoid this.
- `train.txt` / `val.txt` / `test.txt`: the official split, used when present.

AIST++ (60 fps, Y up, taken every 3rd frame as the paper does):
- `motions/NAME.pkl`: a pickle with `smpl_poses` (T, 72), `smpl_trans` (T, 3) and
  `smpl_scaling` (1,); translation in metres is smpl_trans / smpl_scaling. Pickles
  can run code when loaded: they are read with `restricted_load`, which only builds
  numpy arrays, dtypes and plain builtin containers. Never use it for models.
- `wav/MUSIC.wav`: the music, matched by the music id in the name
  (`gBR_sBM_cAll_d04_mBR0_ch01` -> `mBR0.wav`).
- `splits/crossmodal_{train,val,test}.txt` and `ignore_list.txt`, used when present.
"""

from __future__ import annotations

import csv
import re
import zipfile
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError
from ude_core.io.safe_pickle import restricted_load
from ude_core.motion import rotations as rot
from ude_core.motion.motion import Motion

HUMANML3D_FPS = 20.0
AISTPP_FPS = 60.0

# x, y, z (Z up) -> x, z, -y (Y up): a -90 degree turn about +X.
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

AIST_GENRES = {
    "gBR": "break", "gPO": "pop", "gLO": "lock", "gMH": "middle hip-hop", "gLH": "LA-style hip-hop",
    "gHO": "house", "gWA": "waack", "gKR": "krump", "gJS": "street jazz", "gJB": "ballet jazz",
}


# --- shared conversions ------------------------------------------------------------------

def smpl_motion(poses: np.ndarray, trans: np.ndarray, fps: float, z_up: bool = False,
                source: str = "") -> Motion:
    """SMPL / SMPL-H pose parameters -> Motion. poses (T, 72) or (T, >= 66): the first
    22 joints are used (SMPL-H's hand joints dropped; SMPL's two hand joints kept
    when given). `trans` is SMPL's translation: the pelvis is a constant offset from
    it, which canonicalisation removes. z_up: the data is Z up (AMASS)."""
    poses = np.asarray(poses, dtype=np.float64)
    trans = np.asarray(trans, dtype=np.float64)
    where = f"{source}: " if source else ""
    if poses.ndim != 2 or poses.shape[1] < 66:
        raise UDEError(f"{where}poses must be (T, 72) or (T, 156), got {poses.shape}")
    if trans.shape != (len(poses), 3):
        raise UDEError(f"{where}trans must be ({len(poses)}, 3), got {trans.shape}")
    if not (np.isfinite(poses).all() and np.isfinite(trans).all()):
        raise UDEError(f"{where}contains NaN or infinite values")
    aa = np.zeros((len(poses), 24, 3))
    aa[:, :22] = poses[:, :66].reshape(-1, 22, 3)
    if poses.shape[1] == 72:
        aa[:, 22:] = poses[:, 66:72].reshape(-1, 2, 3)
    if z_up:
        root = rot.axis_angle_to_matrix(aa[:, 0])
        aa[:, 0] = rot.matrix_to_axis_angle(Z_UP_TO_Y_UP @ root)
        trans = trans @ Z_UP_TO_Y_UP.T
    return Motion(fps, trans, aa)


def read_amass_npz(path: str | Path) -> Motion:
    """An AMASS-layout npz (poses, trans, mocap_framerate; Z up) -> Motion, Y up."""
    path = Path(path)
    if not path.is_file():
        raise UDEError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = {"poses", "trans"} - set(z.files)
            if missing:
                raise UDEError(f"{path}: not an AMASS pose file (missing {', '.join(sorted(missing))})")
            fps_key = "mocap_framerate" if "mocap_framerate" in z.files else "mocap_frame_rate"
            if fps_key not in z.files:
                raise UDEError(f"{path}: no mocap_framerate")
            return smpl_motion(z["poses"], z["trans"], float(z[fps_key]), z_up=True, source=str(path))
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise UDEError(f"{path}: not a readable npz ({e})") from None


def read_humanml3d_texts(path: str | Path) -> list[tuple[str, float, float]]:
    """(caption, start, end) of each line `caption#tokens#start#end`; NaN or missing
    times mean the whole clip (0, 0)."""
    out = []
    for lineno, line in enumerate(Path(path).read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        parts = line.strip().split("#")
        caption = parts[0].strip()
        if not caption:
            continue
        start = end = 0.0
        if len(parts) >= 4:
            try:
                start, end = float(parts[2]), float(parts[3])
            except ValueError:
                raise UDEError(f"{path}:{lineno}: start/end must be numbers, found {parts[2]!r}, {parts[3]!r}") from None
            if not (np.isfinite(start) and np.isfinite(end)):
                start = end = 0.0
        out.append((caption, start, end))
    return out


def read_humanml3d_joints(path: str | Path) -> np.ndarray:
    joints = np.load(path, allow_pickle=False)
    if joints.ndim != 3 or joints.shape[1:] != (22, 3):
        raise UDEError(f"{path}: HumanML3D joints must be (T, 22, 3), got {joints.shape}")
    return joints


def _split_files(root: Path, names: dict[str, str]) -> dict[str, str]:
    """id -> split from train/val/test files, where they exist."""
    out = {}
    for split, fname in names.items():
        path = root / fname
        if path.is_file():
            for line in path.read_text().split():
                out[line.strip()] = split
    return out


def _save(out: Path, items, info, seed, log):
    """items: (name, source, motion, texts, split or None, tags, audio or None)."""
    from ude_core.motion.features import encode
    from ude_research.data.build import assign_splits
    from ude_research.data.dataset import Clip, MotionDataset

    if not items:
        raise UDEError("no clip could be loaded")
    missing = {it[0]: it[5].get("stratum", it[1]) for it in items if it[4] is None}
    assigned = assign_splits(missing, seed) if missing else {}
    clips, rows, audio, offset, a_off = [], [], [], 0, 0
    for name, source, motion, texts, split, tags, sound in items:
        feats = encode(motion, "rot6d")
        a_start = -1
        if sound is not None:
            a_start, a_off = a_off, a_off + len(sound)
            audio.append(sound)
        clips.append(Clip(name, source, split or assigned[name], list(texts), offset, len(feats), a_start,
                          float(tags.get("bpm", 0.0)), tags))
        rows.append(feats)
        offset += len(feats)
    MotionDataset.save(out, clips, np.concatenate(rows), np.concatenate(audio) if audio else None, "rot6d", info)
    log(f"{out}: {len(clips)} clips ({sum(c.split == 'train' for c in clips)} train)")
    return MotionDataset.load(out)


# --- HumanML3D -----------------------------------------------------------------------------

def load_humanml3d(root: str | Path, out: str | Path, *, smpl_dir: str | Path | None = None,
                   amass_root: str | Path | None = None, seed: int = 0, min_frames: int = 8,
                   log=print) -> tuple:
    """Build a dataset folder from HumanML3D. Returns (dataset, skipped) where skipped
    lists (id, reason) for every clip that could not be made."""
    root = Path(root)
    if not (root / "texts").is_dir():
        raise UDEError(f"{root}: not a HumanML3D folder (no texts/)")
    sources = _humanml3d_sources(root, smpl_dir, amass_root)
    splits = _split_files(root, {"train": "train.txt", "val": "val.txt", "test": "test.txt"})
    items, skipped = [], []
    for text_path in sorted((root / "texts").glob("*.txt")):
        ident = text_path.stem
        try:
            motion = _humanml3d_motion(ident, sources)
            joints_path = root / "new_joints" / f"{ident}.npy"
            if joints_path.is_file():  # their joints are the reference for the clip's length
                n = len(read_humanml3d_joints(joints_path))
                if abs(n - motion.num_frames) > 2:
                    raise UDEError(f"SMPL poses give {motion.num_frames} frames but new_joints has {n}")
                motion = Motion(motion.fps, motion.trans[:n], motion.poses[:n])
            captions = read_humanml3d_texts(text_path)
        except UDEError as e:
            skipped.append((ident, str(e)))
            continue
        base = ident[1:] if ident.startswith("M") else ident
        split = splits.get(ident) or splits.get(base)
        whole = [c for c, s, e in captions if s == 0 and e == 0]
        parts = [(c, s, e) for c, s, e in captions if not (s == 0 and e == 0)]
        tags = {"original": base, "mirrored": ident.startswith("M"), "stratum": "humanml3d"}
        if whole and motion.num_frames >= min_frames:
            items.append((ident, "humanml3d", motion.canonicalize(), whole, split, dict(tags), None))
        for caption, s, e in parts:
            a, b = int(round(s * HUMANML3D_FPS)), int(round(e * HUMANML3D_FPS))
            if b - a < min_frames or a >= motion.num_frames:
                skipped.append((f"{ident}#{s:g}-{e:g}", f"segment of {b - a} frames is too short"))
                continue
            seg = Motion(motion.fps, motion.trans[a:b], motion.poses[a:b]).canonicalize()
            items.append((f"{ident}_{s:g}-{e:g}", "humanml3d", seg, [caption], split, dict(tags, segment=[s, e]), None))
    for ident, reason in skipped:
        log(f"skipped {ident}: {reason}")
    info = {"source": "HumanML3D", "fps": HUMANML3D_FPS, "skipped": len(skipped),
            "licence": "HumanML3D texts: MIT; motions from AMASS (non-commercial research licence)"}
    return _save(Path(out), items, info, seed, log), skipped


def _humanml3d_sources(root: Path, smpl_dir, amass_root) -> dict:
    index = {}
    if amass_root is not None and (root / "index.csv").is_file():
        with open(root / "index.csv", newline="") as f:
            for r in csv.DictReader(f):
                try:
                    name = Path(r["new_name"]).stem
                    index[name] = (r["source_path"], int(r["start_frame"]), int(r["end_frame"]))
                except (KeyError, ValueError):
                    continue
    return {"smpl_dir": Path(smpl_dir) if smpl_dir else None,
            "amass_root": Path(amass_root) if amass_root else None, "index": index}


def _humanml3d_motion(ident: str, src: dict) -> Motion:
    mirrored = ident.startswith("M")
    base = ident[1:] if mirrored else ident
    motion = None
    if src["smpl_dir"] is not None:
        for name in (ident, base):
            path = src["smpl_dir"] / f"{name}.npz"
            if path.is_file():
                motion = read_amass_npz(path).resample(HUMANML3D_FPS)
                mirrored = mirrored and name == base
                break
    if motion is None and base in src["index"]:
        source_path, start, end = src["index"][base]
        path = src["amass_root"] / re.sub(r"^(\./)?(pose_data/)?", "", source_path).replace(".npy", ".npz")
        motion = read_amass_npz(path).resample(HUMANML3D_FPS)
        motion = Motion(motion.fps, motion.trans[start:end], motion.poses[start:end])
    if motion is None:
        raise UDEError("no SMPL poses for it (give smpl_dir, or amass_root with index.csv)")
    return motion.mirror() if mirrored else motion


# --- AIST++ ----------------------------------------------------------------------------

def music_id(sequence: str) -> str:
    """The music id in an AIST++ sequence name: gBR_sBM_cAll_d04_mBR0_ch01 -> mBR0."""
    for part in sequence.split("_"):
        if re.fullmatch(r"m[A-Z]{2}\d+", part):
            return part
    raise UDEError(f"{sequence}: no music id (like mBR0) in the sequence name")


def read_aistpp_motion(path: str | Path) -> Motion:
    """An AIST++ motion pickle -> Motion at 60 fps, metres, Y up."""
    data = restricted_load(path)
    if not isinstance(data, dict):
        raise UDEError(f"{path}: expected a dict of arrays, got {type(data).__name__}")
    missing = {"smpl_poses", "smpl_trans"} - set(data)
    if missing:
        raise UDEError(f"{path}: not an AIST++ motion (missing {', '.join(sorted(missing))})")
    poses = np.asarray(data["smpl_poses"], dtype=np.float64)
    trans = np.asarray(data["smpl_trans"], dtype=np.float64)
    scaling = float(np.asarray(data.get("smpl_scaling", [1.0]), dtype=np.float64).reshape(-1)[0])
    if not (np.isfinite(scaling) and scaling > 0):
        raise UDEError(f"{path}: smpl_scaling must be positive, got {scaling}")
    if poses.ndim != 2 or poses.shape[1] != 72:
        raise UDEError(f"{path}: smpl_poses must be (T, 72), got {poses.shape}")
    return smpl_motion(poses, trans / scaling, AISTPP_FPS, source=str(path))


def load_aistpp(root: str | Path, out: str | Path, *, seed: int = 0, min_frames: int = 8, log=print) -> tuple:
    """Build a dataset folder (motion + music features) from AIST++. Returns (dataset, skipped)."""
    from ude_core.conditions.audio import (
        AUDIO_FRAMES_PER_MOTION_FRAME,
        features_from_file,
    )

    root = Path(root)
    if not (root / "motions").is_dir():
        raise UDEError(f"{root}: not an AIST++ folder (no motions/)")
    wav_dir = next((d for d in (root / "wav", root / "music", root) if d.is_dir() and any(d.glob("*.wav"))), None)
    if wav_dir is None:
        raise UDEError(f"{root}: no music (.wav) found in wav/")
    ignore = set()
    if (root / "ignore_list.txt").is_file():
        ignore = set((root / "ignore_list.txt").read_text().split())
    splits = _split_files(root / "splits", {"train": "crossmodal_train.txt", "val": "crossmodal_val.txt",
                                            "test": "crossmodal_test.txt"})
    items, skipped, music_cache = [], [], {}
    for path in sorted((root / "motions").glob("*.pkl")):
        name = path.stem
        if name in ignore:
            skipped.append((name, "in ignore_list.txt"))
            continue
        try:
            mid = music_id(name)
            wav = wav_dir / f"{mid}.wav"
            if not wav.is_file():
                raise UDEError(f"music {wav.name} not found")
            motion = read_aistpp_motion(path)
            # Every 3rd frame: 60 -> 20 fps, as the paper does.
            motion = Motion(20.0, motion.trans[::3], motion.poses[::3])
            if mid not in music_cache:
                music_cache[mid] = features_from_file(wav)
            audio = music_cache[mid]
            n = min(motion.num_frames, len(audio) // AUDIO_FRAMES_PER_MOTION_FRAME)
            if n < min_frames:
                raise UDEError(f"only {n} frames of motion with music")
            motion = Motion(20.0, motion.trans[:n], motion.poses[:n]).canonicalize()
            sound = audio[:n * AUDIO_FRAMES_PER_MOTION_FRAME]
        except UDEError as e:
            skipped.append((name, str(e)))
            continue
        genre = AIST_GENRES.get(name[:3], "street")
        texts = [f"a person dances to {genre} music", f"someone performs a {genre} dance"]
        tags = {"music_id": mid, "genre": name[:3], "stratum": f"aistpp:{name[:3]}"}
        items.append((name, "aistpp", motion, texts, splits.get(name), tags, sound))
    for name, reason in skipped:
        log(f"skipped {name}: {reason}")
    info = {"source": "AIST++", "fps": 20.0, "skipped": len(skipped),
            "licence": "AIST++ annotations: CC BY 4.0; AIST Dance Video Database terms apply to the music"}
    return _save(Path(out), items, info, seed, log), skipped


# --- command line ------------------------------------------------------------------------

def add_parsers(data_subparsers) -> None:
    """`ude data humanml3d` and `ude data aistpp`, beside `ude data build`."""
    h = data_subparsers.add_parser("humanml3d", help="a dataset folder from a local copy of HumanML3D")
    h.add_argument("--root", required=True, help="the HumanML3D folder (texts/, new_joints/, index.csv)")
    h.add_argument("--smpl-dir", help="one AMASS-layout ID.npz of SMPL poses per clip")
    h.add_argument("--amass-root", help="the AMASS tree that HumanML3D's index.csv points into")
    h.add_argument("--out", required=True, help="dataset folder to write")
    h.add_argument("--seed", type=int, default=0)
    h.set_defaults(func=lambda a: _report(load_humanml3d(a.root, a.out, smpl_dir=a.smpl_dir,
                                                         amass_root=a.amass_root, seed=a.seed)))
    s = data_subparsers.add_parser("aistpp", help="a dataset folder with music from a local copy of AIST++")
    s.add_argument("--root", required=True, help="the AIST++ folder (motions/, wav/, splits/)")
    s.add_argument("--out", required=True, help="dataset folder to write")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=lambda a: _report(load_aistpp(a.root, a.out, seed=a.seed)))


def _report(result) -> int:
    ds, skipped = result
    print(f"{ds.root}: {len(ds.clips)} clips, {len(skipped)} skipped")
    return 0
