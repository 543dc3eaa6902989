"""Splicing a regenerated motion onto the frames it keeps (UDEPipeline.regenerate).

The kept frames are the previous take's own, bit for bit. The new chain has the same
tokens before the join, but the decoder reads tokens in 8 s windows and the window across
the join now holds the new tokens after it, so the new chain's frames for up to 8 s before
the join differ from the kept ones (and beat sync and clean-up see other motion): at the
join the new chain stands up to a metre away along its path and some tens of degrees
away in its joints, for the built-in model. The new frames are therefore moved onto the
kept frame at the join: the path on the floor by a constant offset (a planted foot does
not slide), the height and each joint's rotation by their difference at the join, faded
out over `BLEND_FRAMES` with a smoothstep. There is no pop, and the new motion keeps its
own timing, beats included.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..motion import rotations as rot
from ..motion.motion import Motion

BLEND_FRAMES = 16  # 0.8 s at 20 fps: long enough that a turn of tens of degrees eases in


def splice(old: Motion, new: Motion, boundary: int, blend: int = BLEND_FRAMES) -> Motion:
    """`old`'s frames before `boundary`, then `new`'s from `boundary` on, moved onto old's
    last kept frame; the rest (tokens, segments, texts, provenance) is `new`'s."""
    b = int(boundary)
    if not 0 < b < new.num_frames or b > old.num_frames:
        raise ValueError(f"splice at frame {b} of motions of {old.num_frames} and {new.num_frames} frames")
    rest = new.num_frames - b
    fade = np.zeros(rest)
    k = min(blend, rest)
    x = np.arange(1, k + 1) / (blend + 1)
    fade[:k] = 1.0 - x * x * (3.0 - 2.0 * x)  # 1 at the join, 0 after `blend` frames

    delta = old.trans[b - 1].astype(np.float64) - new.trans[b - 1]
    trans = new.trans[b:].astype(np.float64) + delta * [1.0, 0.0, 1.0]
    trans[:, 1] += delta[1] * fade

    q_new = rot.axis_angle_to_quat(new.poses[b:].astype(np.float64))
    at = rot.axis_angle_to_quat(new.poses[b - 1].astype(np.float64))
    fix = rot.quat_mul(rot.axis_angle_to_quat(old.poses[b - 1].astype(np.float64)), rot.quat_conj(at))
    identity = np.broadcast_to([1.0, 0.0, 0.0, 0.0], fix.shape)
    part = rot.quat_slerp(np.broadcast_to(identity, q_new.shape), np.broadcast_to(fix, q_new.shape),
                          np.broadcast_to(fade[:, None], q_new.shape[:2]))
    poses = rot.quat_to_axis_angle(rot.quat_mul(part, q_new))

    contacts = None
    if old.contacts is not None and new.contacts is not None:
        contacts = np.concatenate([old.contacts[:b], new.contacts[b:]])
    return replace(new, trans=np.concatenate([old.trans[:b], trans.astype(np.float32)]),
                   poses=np.concatenate([old.poses[:b], poses.astype(np.float32)]), contacts=contacts)
