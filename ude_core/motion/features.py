"""Frame features: how a Motion is laid out as vectors for the networks.

Two layouts, named in the model's config (`frame_repr`):
- "ude75": the paper's 75 numbers (root translation + 24 axis-angle rotations),
  used by the `paper` configuration for fidelity with the released model.
- "rot6d": 147 numbers = pelvis height, pelvis velocity on the floor in the body's
  heading frame (2), 24 rotations in the continuous 6D form (144). Axis-angle flips
  near pi and absolute translation drifts without bound; this layout has neither
  problem, so the small `default` model learns it much more easily.
"""

from __future__ import annotations

import numpy as np

from . import rotations as rot
from .motion import Motion

FRAME_DIMS = {"ude75": 75, "rot6d": 147}
ROOT_CHANNELS = 3  # both layouts start with the root, from which the body's whole path is integrated


def channel_weights(frame_dim: int, root_weight: float) -> np.ndarray:
    """Per-channel loss weights (frame_dim,): root_weight on the root channels, 1 elsewhere."""
    w = np.ones(frame_dim, np.float32)
    w[:ROOT_CHANNELS] = root_weight
    return w


def heading_yaw(root_rot: np.ndarray) -> np.ndarray:
    """Yaw angle (about +Y) of the direction the body faces, from root matrices (T,3,3)."""
    forward = root_rot[..., :, 2]  # the root's local +Z in world axes
    return np.arctan2(forward[..., 0], forward[..., 2])


def _yaw_matrix(yaw: np.ndarray) -> np.ndarray:
    aa = np.zeros(yaw.shape + (3,))
    aa[..., 1] = yaw
    return rot.axis_angle_to_matrix(aa)


def encode(motion: Motion, frame_repr: str) -> np.ndarray:
    """Motion -> (T, D) float32 features."""
    if frame_repr == "ude75":
        return motion.to_frames().astype(np.float32)
    if frame_repr != "rot6d":
        raise ValueError(f"unknown frame layout {frame_repr!r} (known: {', '.join(FRAME_DIMS)})")
    mats = rot.axis_angle_to_matrix(motion.poses.astype(np.float64))
    trans = motion.trans.astype(np.float64)
    vel = np.zeros_like(trans)
    vel[1:] = trans[1:] - trans[:-1]
    # Velocity into the heading frame of the frame it arrives at, so "forward" means forward.
    local = np.einsum("tji,tj->ti", _yaw_matrix(heading_yaw(mats[:, 0])), vel)
    feats = np.concatenate([trans[:, 1:2], local[:, [0, 2]], rot.matrix_to_6d(mats).reshape(len(trans), -1)], 1)
    return feats.astype(np.float32)


def decode(features: np.ndarray, frame_repr: str, fps: float = 20.0) -> Motion:
    """(T, D) features -> Motion; the first frame's pelvis starts over the origin."""
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or features.shape[1] != FRAME_DIMS.get(frame_repr, -1):
        raise ValueError(f"features of shape {features.shape} do not match layout {frame_repr!r}")
    if frame_repr == "ude75":
        return Motion.from_frames(features, fps)
    mats = rot.sixd_to_matrix(features[:, 3:].reshape(-1, 24, 6))
    local = np.zeros((len(features), 3))
    local[:, [0, 2]] = features[:, 1:3]
    vel = np.einsum("tij,tj->ti", _yaw_matrix(heading_yaw(mats[:, 0])), local)
    trans = np.cumsum(vel, axis=0)
    trans[:, 1] = features[:, 0]
    return Motion(fps, trans, rot.matrix_to_axis_angle(mats))
