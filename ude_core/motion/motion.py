"""The Motion container: SMPL-24 animation in metres, Y up, and its `.npz` file.

`trans` is the world position of the pelvis joint (not SMPL's `transl` parameter,
which is offset by the body's rest pelvis); `poses` holds 24 local axis-angle
rotations, joint 0 being the global orientation.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import rotations as rot
from ..errors import UDEError, atomic_output
from .skeleton import FOOT_JOINTS, MIRROR, NUM_JOINTS, Skeleton, joints_from_poses

FRAME_DIM = 75  # root translation (3) + 24 axis-angle rotations (72): the UDE frame layout
KIND_TEXT, KIND_AUDIO = 0, 1
MAX_FRAMES = 20 * 60 * 60 * 2  # two hours at 20 fps: far beyond any real request


@dataclass
class Motion:
    fps: float
    trans: np.ndarray  # (T, 3)
    poses: np.ndarray  # (T, 24, 3)
    tokens: np.ndarray | None = None  # (N,) motion codebook indices
    segments: np.ndarray | None = None  # (S, 3) start frame, end frame, kind
    texts: list[str] = field(default_factory=list)
    contacts: np.ndarray | None = None  # (T, 4) booleans, ude_core.motion.contacts.CONTACT_NAMES
    provenance: dict | None = None  # what made it (ude_core.inference.provenance), JSON-serialisable

    def __post_init__(self):
        self.fps = float(self.fps)
        self.trans = np.asarray(self.trans, dtype=np.float32).reshape(-1, 3)
        self.poses = np.asarray(self.poses, dtype=np.float32).reshape(-1, NUM_JOINTS, 3)
        if len(self.trans) != len(self.poses):
            raise UDEError(f"motion has {len(self.trans)} translations but {len(self.poses)} poses")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise UDEError(f"motion fps must be positive, got {self.fps}")
        if len(self.poses) == 0:
            raise UDEError("motion has no frames")
        if self.contacts is not None:
            self.contacts = np.asarray(self.contacts, dtype=bool)
            if self.contacts.shape != (len(self.poses), 4):
                raise UDEError(f"motion contacts must have shape ({len(self.poses)}, 4), "
                               f"got {self.contacts.shape}")

    @property
    def num_frames(self) -> int:
        return len(self.poses)

    @property
    def seconds(self) -> float:
        return self.num_frames / self.fps

    def joints(self, skeleton: Skeleton | None = None) -> np.ndarray:
        """World joint positions (T, 24, 3) by forward kinematics."""
        return joints_from_poses(self.poses.astype(np.float64), self.trans.astype(np.float64),
                                 skeleton).astype(np.float32)

    # --- the 75-number UDE frame layout -------------------------------------------------
    def to_frames(self) -> np.ndarray:
        return np.concatenate([self.trans, self.poses.reshape(-1, 72)], axis=1)

    @classmethod
    def from_frames(cls, frames: np.ndarray, fps: float = 20.0, **kw) -> "Motion":
        frames = np.asarray(frames)
        if frames.ndim != 2 or frames.shape[1] != FRAME_DIM:
            raise ValueError(f"UDE frames must have shape (T, {FRAME_DIM}), got {frames.shape}")
        return cls(fps, frames[:, :3], frames[:, 3:].reshape(-1, NUM_JOINTS, 3), **kw)

    # --- edits; each returns a new Motion ---------------------------------------------
    def sample_at(self, times) -> tuple[np.ndarray, np.ndarray]:
        """Translation (K,3) and axis-angle poses (K,24,3) at any instants (seconds):
        linear for translation, slerp for rotations; outside the clip the end poses hold."""
        f = np.clip(np.asarray(times, dtype=np.float64) * self.fps, 0, self.num_frames - 1)
        i0 = np.clip(np.floor(f).astype(int), 0, max(self.num_frames - 2, 0))
        i1 = np.minimum(i0 + 1, self.num_frames - 1)
        w = f - i0
        trans = self.trans[i0] * (1 - w[:, None]) + self.trans[i1] * w[:, None]
        q = rot.axis_angle_to_quat(self.poses.astype(np.float64))
        qs = rot.quat_slerp(q[i0], q[i1], np.broadcast_to(w[:, None], (len(f), NUM_JOINTS)))
        return trans.astype(np.float64), rot.quat_to_axis_angle(qs)

    def resample(self, fps: float) -> "Motion":
        """The same duration (frames / fps) at another frame rate; segments follow."""
        if not fps > 0:
            raise UDEError(f"target fps must be positive, got {fps}")
        if abs(fps - self.fps) < 1e-9:
            return replace(self, fps=fps)
        n = max(1, round(self.num_frames * fps / self.fps))
        trans, poses = self.sample_at(np.arange(n) / fps)
        segments = None
        if self.segments is not None:
            scale = [fps / self.fps, fps / self.fps, 1]
            segments = np.minimum(np.round(self.segments * scale), [n, n, 1]).astype(np.int64)
        contacts = None
        if self.contacts is not None:
            from .contacts import resample_contacts

            contacts = resample_contacts(self.contacts, self.fps, np.arange(n) / fps)
        return replace(self, fps=fps, trans=trans, poses=poses, segments=segments, tokens=None,
                       contacts=contacts)

    def canonicalize(self, floor: bool = True) -> "Motion":
        """First frame faces +Z with its pelvis over the origin; with `floor`, the lowest
        foot of the whole clip touches y = 0 (heights are kept otherwise)."""
        joints = self.joints()
        across = joints[0, 1] - joints[0, 2] + joints[0, 16] - joints[0, 17]  # right -> left
        yaw = np.arctan2(across[2], across[0])  # angle that turns `across` onto +X
        turn = rot.axis_angle_to_matrix(np.array([0.0, yaw, 0.0]))
        root = rot.axis_angle_to_matrix(self.poses[:, 0].astype(np.float64))
        poses = self.poses.copy()
        poses[:, 0] = rot.matrix_to_axis_angle(turn @ root)
        trans = (self.trans - self.trans[0] * [1, 0, 1]) @ turn.T
        if floor:
            trans[:, 1] -= joints[:, FOOT_JOINTS, 1].min()
        return replace(self, trans=trans, poses=poses)

    def mirror(self) -> "Motion":
        """Swap left and right: reflect through the body's sagittal (YZ) plane."""
        poses = self.poses[:, MIRROR] * np.array([1, -1, -1], dtype=np.float32)
        trans = self.trans * np.array([-1, 1, 1], dtype=np.float32)
        from .contacts import CONTACT_MIRROR

        contacts = None if self.contacts is None else self.contacts[:, CONTACT_MIRROR]
        return replace(self, trans=trans, poses=poses, tokens=None, contacts=contacts,
                       texts=[swap_left_right(t) for t in self.texts])

    # --- files --------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        data = {"fps": np.float64(self.fps), "trans": self.trans, "poses": self.poses,
                "joints": self.joints()}
        if self.tokens is not None:
            data["tokens"] = np.asarray(self.tokens, dtype=np.int64)
        if self.segments is not None:
            data["segments"] = np.asarray(self.segments, dtype=np.int64).reshape(-1, 3)
        if self.texts:
            data["texts"] = np.array(self.texts, dtype=str)
        if self.contacts is not None:
            data["contacts"] = np.asarray(self.contacts, dtype=bool)
        if self.provenance is not None:
            data["provenance"] = np.array(json.dumps(self.provenance, ensure_ascii=False))
        with atomic_output(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **data)

    @classmethod
    def load(cls, path: str | Path) -> "Motion":
        path = Path(path)
        if not path.is_file():
            raise UDEError(f"{path}: no such file")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = {"fps", "trans", "poses"} - set(z.files)
                if missing:
                    raise UDEError(f"{path}: not a motion file (missing {', '.join(sorted(missing))})")
                m = cls(float(z["fps"]), z["trans"], z["poses"],
                        tokens=z["tokens"] if "tokens" in z.files else None,
                        segments=z["segments"] if "segments" in z.files else None,
                        texts=[str(t) for t in z["texts"]] if "texts" in z.files else [],
                        contacts=z["contacts"] if "contacts" in z.files else None,
                        provenance=_provenance(z, path))
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise UDEError(f"{path}: not a readable .npz motion file ({e})") from None
        if m.num_frames > MAX_FRAMES:
            raise UDEError(f"{path}: {m.num_frames} frames is more than the limit of {MAX_FRAMES}")
        if not (np.isfinite(m.trans).all() and np.isfinite(m.poses).all()):
            raise UDEError(f"{path}: contains NaN or infinite values")
        return m


def _provenance(z, path: Path) -> dict | None:
    if "provenance" not in z.files:
        return None
    try:
        record = json.loads(str(z["provenance"]))
    except json.JSONDecodeError as e:
        raise UDEError(f"{path}: its provenance is not valid JSON ({e})") from None
    if not isinstance(record, dict):
        raise UDEError(f"{path}: its provenance is not a JSON object")
    return record


def swap_left_right(text: str) -> str:
    """Swap the words left/right in a description, keeping case ("Left hand" -> "Right hand")."""
    import re

    pairs = {"left": "right", "right": "left"}

    def sub(m):
        word = m.group(0)
        out = pairs[word.lower()]
        return out.capitalize() if word[0].isupper() else out

    return re.sub(r"\b(left|right)\b", sub, text, flags=re.IGNORECASE)
