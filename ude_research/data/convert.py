"""One source clip to SMPL-24 at 20 fps: retarget, scale the root to SMPL's legs, trim glitches."""

from __future__ import annotations

import numpy as np

from ude_core.errors import UDEError
from ude_core.motion.motion import Motion
from ude_research.data.sources import SourceClip, cmu_fps

TARGET_FPS = 20.0
MIN_FRAMES = 8  # 0.4 s at 20 fps: two motion tokens


def _leg_length(bvh, plan) -> float:
    rest = bvh.rest_positions()
    m = plan.mapping
    legs = [np.linalg.norm(rest[m[f"{s}_Knee"]] - rest[m[f"{s}_Hip"]])
            + np.linalg.norm(rest[m[f"{s}_Ankle"]] - rest[m[f"{s}_Knee"]]) for s in "LR"]
    return float(np.mean(legs)) * plan.unit


def smpl_leg_length() -> float:
    from ude_core.motion.skeleton import Skeleton

    r = Skeleton().rest_positions()
    return float(np.mean([np.linalg.norm(r[4] - r[1]) + np.linalg.norm(r[7] - r[4]),
                          np.linalg.norm(r[5] - r[2]) + np.linalg.norm(r[8] - r[5])]))


def trim_glitches(motion: Motion, jump_speed: float = 3.0, limb_speed: float = 20.0,
                  snap_speed: float = 15.0, ends: float = 0.1) -> tuple[Motion, int, int]:
    """Cut frames at a clip's ends where the root teleports (a step more than
    `jump_speed` m/s faster than its neighbours) or a limb snaps (a joint, relative to
    the pelvis, more than `limb_speed` m/s faster than its neighbours, or faster than
    `snap_speed` at all: the CMU conversions blend from a calibration T-pose into the
    capture over a few frames); a jump in the middle is an error."""
    if motion.num_frames < 4:
        return motion, 0, 0
    root = np.linalg.norm(np.diff(motion.trans, axis=0), axis=1) * motion.fps
    local = motion.joints() - motion.trans[:, None]
    limb = np.linalg.norm(np.diff(local, axis=0), axis=2).max(axis=1) * motion.fps

    def jumps(v, limit):
        pad = np.pad(v, 5, mode="reflect" if len(v) > 5 else "edge")  # "edge" would copy an end glitch
        med = np.array([np.median(pad[i:i + 11]) for i in range(len(v))])
        return v - med > limit

    bad = jumps(root, jump_speed) | jumps(limb, limb_speed)
    at_ends = np.flatnonzero(bad | (limb > snap_speed))
    if not len(at_ends):
        return motion, 0, 0
    n = motion.num_frames
    # the CMU calibration T-poses last up to half a second; short clips keep their middle
    edge = max(3, int(ends * n), min(int(motion.fps / 2), n // 4))
    head = at_ends[at_ends < edge]
    tail = at_ends[at_ends >= n - 1 - edge]
    middle = np.setdiff1d(np.flatnonzero(bad), np.concatenate([head, tail]))
    if len(middle):
        i = int(middle[0])
        what = f"root jumps {root[i] / motion.fps:.2f} m" if jumps(root, jump_speed)[i] else \
            f"a joint jumps {limb[i] / motion.fps:.2f} m"
        raise UDEError(f"{what} between frames {i} and {i + 1}")
    a = int(head.max()) + 1 if len(head) else 0
    b = int(tail.min()) + 1 if len(tail) else n
    if b - a < 2:
        raise UDEError(f"glitches all through the clip (frames 0-{a} and {b}-{n} would be cut)")
    return Motion(motion.fps, motion.trans[a:b], motion.poses[a:b]), a, n - b


def convert_clip(spec: SourceClip, smpl_leg: float | None = None) -> tuple[Motion, dict]:
    """BVH -> canonical 20 fps SMPL Motion, and what was done to it."""
    from ude_core.io.bvh import read_bvh
    from ude_core.io.bvh_to_smpl import bvh_to_motion, plan_retarget

    bvh = read_bvh(spec.path)
    fps = spec.fps
    file_fps = 1.0 / bvh.frame_time
    if spec.source == "cmu":
        fps = cmu_fps(spec.labels.get("csv"), bvh.num_frames, file_fps)
    motion = bvh_to_motion(bvh, fps=fps)
    if spec.drop_first:
        motion = Motion(motion.fps, motion.trans[1:], motion.poses[1:])
    plan = plan_retarget(bvh)
    leg = _leg_length(bvh, plan)
    if not leg > 0:
        raise UDEError("legs of zero length")
    scale = (smpl_leg or smpl_leg_length()) / leg
    motion = Motion(motion.fps, motion.trans * scale, motion.poses)
    motion, head, tail = trim_glitches(motion)
    motion = motion.resample(TARGET_FPS).canonicalize()
    if motion.num_frames < MIN_FRAMES:
        raise UDEError(f"only {motion.num_frames} frames at 20 fps (fewer than {MIN_FRAMES})")
    if not (np.isfinite(motion.trans).all() and np.isfinite(motion.poses).all()):
        raise UDEError("conversion produced NaN or infinite values")
    info = {"source_fps": round(float(fps or file_fps), 4), "file_fps": round(file_fps, 4),
            "body_scale": round(scale, 4), "trimmed_frames": [head, tail]}
    return motion, info


def convert_worker(args):
    spec, smpl_leg = args
    try:
        motion, info = convert_clip(spec, smpl_leg)
        return spec.name, spec.labels.get("conversion", spec.source), motion, info, None
    except UDEError as e:
        return spec.name, spec.labels.get("conversion", spec.source), None, None, one_line(str(e))
    except Exception as e:  # a bug or an unforeseen file: still reported, never dropped silently
        return spec.name, spec.labels.get("conversion", spec.source), None, None, \
            one_line(f"{type(e).__name__}: {e}")


def one_line(text: str) -> str:
    return " ".join(text.split())[:300]


def dominant_side(motion: Motion, limb: str, ratio: float = 2.0) -> str | None:
    """'left' / 'right' when one wrist (or ankle) travels `ratio` times further than
    the other relative to the pelvis; None when both are used."""
    j = motion.joints()
    a, b = (20, 21) if limb == "hand" else (7, 8)
    path = [np.linalg.norm(np.diff(j[:, k] - j[:, 0], axis=0), axis=1).sum() for k in (a, b)]
    if path[0] > ratio * path[1]:
        return "left"
    if path[1] > ratio * path[0]:
        return "right"
    return None
