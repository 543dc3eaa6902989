"""The processed training set on disk, and random training windows from it.

A dataset folder (written by `ude data build`, or by the HumanML3D / AIST++ loaders):

    clips.json        list of clips: name, source, split, texts, frame range, audio range
    motion.npy        (F, D) frame features of every clip, concatenated (20 fps)
    audio.npy         (A, 438) audio features at 60 fps for clips paired with music (optional)
    stats.npz         motion_mean/std and audio_mean/std over the train split
    splits.json       clip names per split (so a rebuild keeps the split)

Training windows are cropped at random and turned to face +Z at their first frame
(and, in the ude75 layout, moved to start over the origin), so the model always starts
from the same heading, as generation does.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError, atomic_output
from ude_core.motion import rotations as rot
from ude_core.motion.features import FRAME_DIMS

SPLITS = ("train", "val", "test")
AUDIO_PER_FRAME = 3  # 60 fps audio features per 20 fps motion frame


@dataclass
class Clip:
    name: str
    source: str  # "bandai", "cmu", "humanml3d", "aistpp", ...
    split: str
    texts: list[str]
    start: int  # first row in motion.npy
    length: int  # frames
    audio_start: int = -1  # first row in audio.npy, -1 when the clip has no music
    bpm: float = 0.0
    tags: dict = field(default_factory=dict)  # content/style labels, mirrored flag, ...

    @property
    def has_audio(self) -> bool:
        return self.audio_start >= 0


@dataclass
class Batch:
    motion: np.ndarray  # (B, T, D) normalised features, zero past each length
    lengths: np.ndarray  # (B,) valid frames, multiples of 4
    texts: list[str]
    clips: list[Clip] = field(default_factory=list)
    starts: list[int] = field(default_factory=list)  # each window's first frame in its clip

    def mask(self) -> np.ndarray:
        return np.arange(self.motion.shape[1])[None] < self.lengths[:, None]


def face_forward(features: np.ndarray, frame_repr: str) -> np.ndarray:
    """Turn a window about +Y so its first frame faces +Z. In rot6d only the root
    rotation changes (velocities are in the heading frame); in ude75 the whole window
    is turned and moved so that it starts over the origin."""
    if frame_repr == "ude75":
        from ude_core.motion.motion import Motion

        m = Motion.from_frames(features).canonicalize(floor=False)
        return m.to_frames().astype(np.float32)
    out = features.copy()
    cols = out[:, 3:9].reshape(-1, 2, 3)  # root matrix columns 0 and 1
    r0 = rot.sixd_to_matrix(features[0, 3:9].astype(np.float64))
    yaw = np.arctan2(r0[0, 2], r0[2, 2])
    turn = rot.axis_angle_to_matrix(np.array([0.0, -yaw, 0.0]))
    out[:, 3:9] = (cols @ turn.T).reshape(-1, 6)
    return out


class MotionDataset:
    def __init__(self, root: Path, clips: list[Clip], motion: np.ndarray, audio: np.ndarray | None,
                 stats: dict[str, np.ndarray], frame_repr: str = "rot6d"):
        self.root, self.clips, self.motion, self.audio, self.stats = root, clips, motion, audio, stats
        self.frame_repr = frame_repr

    # --- files --------------------------------------------------------------------------
    @classmethod
    def load(cls, root: str | Path) -> "MotionDataset":
        root = Path(root)
        if not (root / "clips.json").is_file():
            raise UDEError(f"{root}: not a dataset folder (no clips.json; build one with `ude data build`)")
        meta = json.loads((root / "clips.json").read_text())
        clips = [Clip(**c) for c in meta["clips"]]
        motion = np.load(root / "motion.npy", mmap_mode="r")
        audio = np.load(root / "audio.npy", mmap_mode="r") if (root / "audio.npy").is_file() else None
        with np.load(root / "stats.npz") as z:
            stats = {k: z[k] for k in z.files}
        return cls(root, clips, motion, audio, stats, meta.get("frame_repr", "rot6d"))

    @staticmethod
    def save(root: str | Path, clips: list[Clip], motion: np.ndarray, audio: np.ndarray | None,
             frame_repr: str = "rot6d", info: dict | None = None) -> "MotionDataset":
        """Write a dataset folder; statistics come from the train split."""
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        if motion.shape[1] != FRAME_DIMS[frame_repr]:
            raise UDEError(f"motion features have {motion.shape[1]} columns, layout {frame_repr} needs "
                           f"{FRAME_DIMS[frame_repr]}")
        stats = compute_stats(clips, motion, audio)
        for name, array in (("motion.npy", motion), ("audio.npy", audio)):
            if array is not None:
                with atomic_output(root / name) as tmp, open(tmp, "wb") as f:
                    np.save(f, np.ascontiguousarray(array, dtype=np.float32))
        with atomic_output(root / "stats.npz") as tmp, open(tmp, "wb") as f:
            np.savez(f, **stats)
        splits = {s: sorted({c.name for c in clips if c.split == s}) for s in SPLITS}
        for name, doc in (("splits.json", splits),
                          ("clips.json", {"frame_repr": frame_repr, "info": info or {},
                                          "clips": [asdict(c) for c in clips]})):
            with atomic_output(root / name) as tmp:
                tmp.write_text(json.dumps(doc, indent=1))
        return MotionDataset.load(root)

    # --- access -------------------------------------------------------------------------
    def split(self, name: str, audio: bool | None = None) -> list[Clip]:
        out = [c for c in self.clips if c.split == name]
        return out if audio is None else [c for c in out if c.has_audio == audio]

    def normalise_motion(self, x: np.ndarray) -> np.ndarray:
        return (x - self.stats["motion_mean"]) / self.stats["motion_std"]

    def normalise_audio(self, x: np.ndarray) -> np.ndarray:
        return (x - self.stats["audio_mean"]) / self.stats["audio_std"]

    def clip_features(self, clip: Clip) -> np.ndarray:
        return np.asarray(self.motion[clip.start:clip.start + clip.length])

    def clip_audio(self, clip: Clip) -> np.ndarray:
        if not clip.has_audio or self.audio is None:
            raise UDEError(f"clip {clip.name} has no music")
        return np.asarray(self.audio[clip.audio_start:clip.audio_start + clip.length * AUDIO_PER_FRAME])

    def window_beats(self, clip: Clip, start: int, frames: int) -> np.ndarray:
        """The music beats of `frames` motion frames of a music clip from `start`, in motion
        frames from the window's start (fractional: the audio runs at 3 frames per frame)."""
        from ude_core.conditions.audio import BEAT_COLUMN

        a = clip.audio_start + start * AUDIO_PER_FRAME
        column = np.asarray(self.audio[a:a + frames * AUDIO_PER_FRAME, BEAT_COLUMN])
        return np.flatnonzero(column > 0.5) / AUDIO_PER_FRAME

    def sample(self, clips: list[Clip], batch: int, frames: int, rng: np.random.Generator,
               p: np.ndarray | None = None) -> Batch:
        """Random windows of at most `frames` frames (whole tokens), one text per clip;
        clips drawn uniformly or with probabilities p (`stratum_weights`)."""
        if not clips:
            raise UDEError("no clips to sample from")
        picks = [clips[i] for i in draw_clips(len(clips), batch, rng, p)]
        out = np.zeros((batch, frames, self.motion.shape[1]), dtype=np.float32)
        lengths = np.zeros(batch, dtype=np.int64)
        texts, starts = [], []
        for i, clip in enumerate(picks):
            n = min(frames, clip.length) // 4 * 4
            if n == 0:
                raise UDEError(f"clip {clip.name} is shorter than one motion token")
            s = int(rng.integers(0, clip.length - n + 1))
            starts.append(s)
            window = face_forward(np.asarray(self.motion[clip.start + s:clip.start + s + n]), self.frame_repr)
            out[i, :n] = self.normalise_motion(window)
            lengths[i] = n
            texts.append(clip.texts[int(rng.integers(0, len(clip.texts)))] if clip.texts else "")
        return Batch(out, lengths, texts, picks, starts)


def draw_clips(n: int, batch: int, rng: np.random.Generator, p: np.ndarray | None = None) -> np.ndarray:
    """`batch` indices into n clips: uniform (the stream runs made before weights existed
    keep), or with probabilities p."""
    return rng.integers(0, n, batch) if p is None else rng.choice(n, batch, p=p)


def is_dance(clip: Clip) -> bool:
    """A dance clip of the data build (Bandai's dance kinds, CMU's dance subject)."""
    return dance_tags(clip.tags)


def dance_tags(tags: dict) -> bool:
    """Whether a clip's tags are a dance's (is_dance)."""
    return tags.get("content", "").startswith("dance") or tags.get("stratum") == "cmu:dance"


def stratum_weights(clips: list[Clip], balance: float) -> np.ndarray | None:
    """Sampling probabilities that lift rare kinds of motion: each clip weighs
    (clips in its stratum) ** -balance, so 0 keeps clips uniform (None) and 1 gives every
    stratum the same share. Bandai set 1 has 38 walk-back clips against 861 runs in set 2;
    drawn uniformly, a prompt to walk backwards is 0.6 % of the text batches and the model
    walks forwards anyway. The stratum is the build's `tags["stratum"]`, else the source."""
    if balance < 0:
        raise UDEError(f"balance must be 0 or more, got {balance}")
    if balance == 0 or not clips:
        return None
    keys = [c.tags.get("stratum", c.source) for c in clips]
    counts = Counter(keys)
    w = np.array([counts[k] ** -balance for k in keys])
    return w / w.sum()


def compute_stats(clips: list[Clip], motion: np.ndarray, audio: np.ndarray | None) -> dict[str, np.ndarray]:
    train = [c for c in clips if c.split == "train"] or clips
    rows = np.concatenate([np.asarray(motion[c.start:c.start + c.length]) for c in train])
    stats = {"motion_mean": rows.mean(0), "motion_std": np.maximum(rows.std(0), 1e-3)}
    music = [c for c in train if c.has_audio]
    if audio is not None and music:
        a = np.concatenate([np.asarray(audio[c.audio_start:c.audio_start + c.length * AUDIO_PER_FRAME])
                            for c in music])
        stats["audio_mean"], stats["audio_std"] = a.mean(0), np.maximum(a.std(0), 1e-3)
    return {k: v.astype(np.float32) for k, v in stats.items()}
