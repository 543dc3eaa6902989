"""Time warps of a Motion through anchor times, with a playback rate that stays smooth.

Beat sync uses them to move a motion's kinematic beats onto the music's; the data build
uses them to pair dance with synthetic music.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..motion.motion import Motion


def warp_map(src_times, dst_times, t, smooth: bool = True) -> np.ndarray:
    """The warp through the anchors (src_times[i] -> dst_times[i]) evaluated at source times t.

    smooth=False: piecewise linear. smooth=True: the same anchors with a continuous
    rate d(dst)/d(src) that is flat at every anchor: it eases (a half cosine) from the
    rate at one anchor (the mean slope of its two segments) to the next one's, plus a
    sin^2 bump that makes each segment end on its anchor. An anchor sits on a minimum
    of the joint speed; a kink in the rate there (the speed jumps by the ratio of the
    two slopes) would move that minimum away from it. Outside the anchors the rate is
    the overall one.
    """
    src = np.asarray(src_times, dtype=np.float64)
    dst = np.asarray(dst_times, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if not smooth:
        return np.interp(t, src, dst)
    slopes = np.diff(dst) / np.diff(src)
    rate = (dst[-1] - dst[0]) / (src[-1] - src[0])
    at = np.concatenate([[slopes[0]], (slopes[1:] + slopes[:-1]) / 2, [slopes[-1]]])  # per anchor
    i = np.clip(np.searchsorted(src, t, side="right") - 1, 0, len(src) - 2)
    length = src[i + 1] - src[i]
    x = np.clip(t - src[i], 0, length) / length  # 0..1 in the segment
    r0, r1 = at[i], at[i + 1]
    bump = 2 * slopes[i] - r0 - r1  # makes the segment's integral its length
    # integral of r0 + (r1 - r0) (1 - cos(pi x)) / 2 + bump sin^2(pi x) over [0, x] (times length)
    curved = dst[i] + length * (r0 * x + (r1 - r0) * (x - np.sin(np.pi * x) / np.pi) / 2
                                + bump * (x / 2 - np.sin(2 * np.pi * x) / (4 * np.pi)))
    low = np.minimum(np.minimum(r0, r1), r0 + bump * 0.5)  # a rate that nears zero: keep linear
    out = np.where(low > 0.2 * slopes[i], curved, dst[i] + slopes[i] * x * length)
    return np.where(t < src[0], dst[0] + (t - src[0]) * rate,
                    np.where(t > src[-1], dst[-1] + (t - src[-1]) * rate, out))


def time_warp(motion: Motion, src_times, dst_times, fps: float | None = None,
              smooth: bool = True) -> Motion:
    """Time warp through anchors: the pose at source time src_times[i] (seconds) is
    shown at dst_times[i]; both must increase strictly. The output starts at
    dst_times[0] (its time 0) and ends at dst_times[-1], sampled at `fps` (default the
    motion's); translation is interpolated linearly, rotations with slerp. Between
    anchors the warp is linear (smooth=False) or has a continuous rate (see warp_map)."""
    src = np.asarray(src_times, dtype=np.float64)
    dst = np.asarray(dst_times, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 1 or len(src) < 2:
        raise ValueError("time warp needs at least two matching anchor times")
    if np.any(np.diff(src) <= 0) or np.any(np.diff(dst) <= 0):
        raise ValueError("time warp anchors must increase strictly")
    fps = motion.fps if fps is None else float(fps)
    n = int(np.floor((dst[-1] - dst[0]) * fps + 1e-6)) + 1
    tau = dst[0] + np.arange(n) / fps
    if smooth:  # invert the monotone map on a fine grid of source times
        fine = np.linspace(src[0], src[-1], max(2, int((src[-1] - src[0]) * 1000) + 2))
        t = np.interp(tau, warp_map(src, dst, fine, smooth=True), fine)
    else:
        t = np.interp(tau, dst, src)
    trans, poses = motion.sample_at(t)
    contacts = None
    if motion.contacts is not None:
        from ..motion.contacts import resample_contacts

        contacts = resample_contacts(motion.contacts, motion.fps, t)
    return replace(motion, fps=fps, trans=trans, poses=poses, tokens=None, segments=None, contacts=contacts)
