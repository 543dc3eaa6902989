"""Best of several drafts: the draft whose movement is most like the retrieved clips'.

A prompt's condition holds the tokens of the training clips whose descriptions lie nearest
it (conditions/retrieval.py). The UTT borrows from them but, trained for hours on two
cores, often loses what they do: a turn that does not turn, a stroll at a jog. So a text
segment can be drawn as several drafts from its seed, each decoded by the VQ (cheap), and
the one kept whose coarse movement lies nearest the retrieved clips' decoded movement.

The comparison is a short description of a motion in physical units (`describe`): travel
velocity forward and sideways in the body's starting frame, path speed, turning rate,
pelvis height, and for the head, wrists, knees and feet their height over the pelvis
(mean, highest, lowest) and their speed relative to it. The distance divides each of
these by its spread over the drafts and the references (at least MIN_SPREAD): where the
drafts all travel alike and differ in a turn or a head drop, the turn or the head drop
decides (the plain Euclidean distance, in which a few centimetres of a bow weigh little
against travel, passed 1 point fewer of the held-out prompts). Pure numpy; the pipeline
does the sampling and decoding.
"""

from __future__ import annotations

import numpy as np

PELVIS, L_HIP, R_HIP = 0, 1, 2
# head, wrists, knees, ankles, feet (SMPL-24 indices)
LIMBS = (15, 20, 21, 4, 5, 7, 8, 10, 11)
MIN_SPREAD = 0.05  # pick: the least spread a dimension is divided by (m, m/s, rad/s)


def describe(joints: np.ndarray, fps: float) -> np.ndarray:
    """(T, 24, 3) world joints, Y up, T >= 2 -> (6 + 4 * len(LIMBS),) description."""
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (24, 3) or len(j) < 2:
        raise ValueError(f"joints must have shape (T >= 2, 24, 3), got {j.shape}")
    across = j[:, L_HIP] - j[:, R_HIP]  # towards the body's left
    facing = np.stack([-across[:, 2], across[:, 0]], axis=1)  # (x, z) on the floor
    heading = np.unwrap(np.arctan2(facing[:, 0], facing[:, 1]))
    c, s = np.cos(-heading[0]), np.sin(-heading[0])
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # the start faces +Z
    j = (j - j[0, PELVIS] * np.array([1.0, 0.0, 1.0])) @ turn.T
    seconds = (len(j) - 1) / fps
    root = j[:, PELVIS]
    net = (root[-1] - root[0]) / seconds
    path = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1).sum() / seconds
    rel = j[:, LIMBS] - root[:, None]
    height = rel[..., 1]
    speed = np.linalg.norm(np.diff(rel, axis=0), axis=2).mean(0) * fps
    return np.concatenate([[net[2], net[0], path, (heading[-1] - heading[0]) / seconds,
                            root[:, 1].mean(), root[:, 1].min()],
                           height.mean(0), height.max(0), height.min(0), speed])


def pick(drafts: np.ndarray, references: np.ndarray) -> int:
    """Index of the draft (rows of `drafts`, descriptions) nearest the references' on
    average (rows of `references`), each dimension in units of its spread over both; the
    first draft when there is no reference."""
    drafts, references = np.atleast_2d(drafts), np.atleast_2d(references)
    if references.size == 0:
        return 0
    scale = np.maximum(np.concatenate([drafts, references]).std(axis=0), MIN_SPREAD)
    d = np.linalg.norm((drafts[:, None] - references[None]) / scale, axis=-1).mean(1)
    return int(d.argmin())
