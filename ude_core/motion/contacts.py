"""Foot contacts: which part of which foot is planted on the floor, frame by frame.

Four columns, CONTACT_NAMES: the heel (SMPL's ankle joint) and the toe (SMPL's "foot"
joint, the ball of the foot) of each foot. A joint is in contact while it is near the floor
and slow for the body it carries: the speed limits grow with the body's own speed, because
a decoded foot often glides while it bears the weight of a travelling body; a joint
touching the floor counts unless it is plainly the swinging foot; a heel's contact ends as
it lifts. Two thresholds each for height and speed (hysteresis) keep the state from
flickering when a foot hovers at the limit, and spans or gaps shorter than a tenth of a
second are dropped, so the result reads like an animator's contact keys. A foot that drags
far from where it was planted is planted anew (ContactConfig.max_drift). Speeds are per
second and durations in seconds, so any frame rate gives the same spans.

The floor is y = 0. Heights are measured from each joint's own resting height: the ankle
joint sits above the sole (SMPL's mean foot: 6 cm with the toe on the floor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import Skeleton

CONTACT_NAMES = ("left_heel", "left_toe", "right_heel", "right_toe")
CONTACT_JOINTS = (7, 10, 8, 11)  # L_Ankle, L_Foot, R_Ankle, R_Foot
CONTACT_MIRROR = (2, 3, 0, 1)  # column of each contact's left/right partner
LEGS = ((1, 4, 7, 10), (2, 5, 8, 11))  # hip, knee, ankle, toe of the left and right leg


@dataclass(frozen=True)
class ContactConfig:
    height_on: float = 0.04  # metres above the joint's resting height: contact may start
    height_off: float = 0.06  # contact ends above this
    speed_on: float = 0.30  # m/s: contact may start below this
    speed_off: float = 0.55  # contact ends above this
    # A generated foot often slides while it bears the body's weight: its stance is slow only
    # next to its swing. The speed limits grow by these fractions of the body's own speed
    # over the floor, so a stance foot gliding under a travelling body is still a contact
    # (and gets locked), while a foot at rest needs the plain limits above.
    body_on: float = 0.35
    body_off: float = 0.5
    # A joint touching the floor bears weight even while a decoded foot glides over it,
    # unless it is plainly the swinging foot (more than twice as fast as the other one)
    touch_height: float = 0.015
    touch_speed: float = 1.5
    lift_off: float = 0.02  # metres: a heel's contact ends when it rises this far above its lowest point in it
    min_span: float = 0.1  # seconds: shorter contacts are noise
    min_gap: float = 0.1  # seconds: shorter lifts are noise
    # A planted joint stays put: in every motion clip of the data build (6348, mirrors
    # included; the music pairs are time-warped copies of them) no contact's joint moved
    # more than 0.28 m over the floor from where it was planted. A generated foot dragged
    # for seconds is no contact past this; it may plant again after `replant` seconds, a
    # step's swing, so that the clean-up re-plants it instead of holding the whole body back
    # over one place.
    max_drift: float = 0.5  # metres
    replant: float = 0.25  # seconds


def heel_height(skeleton: Skeleton | None = None) -> float:
    """Height of the ankle joint above the floor with the toe on it (rest pose)."""
    rest = (skeleton or Skeleton()).rest_positions()
    return float(np.mean([rest[a, 1] - rest[t, 1] for _, _, a, t in LEGS]))


def rest_heights(skeleton: Skeleton | None = None) -> np.ndarray:
    """(4,) resting height above the floor of each contact joint."""
    h = max(heel_height(skeleton), 0.0)
    return np.array([h, 0.0, h, 0.0])


def ground_level(joints: np.ndarray, skeleton: Skeleton | None = None) -> np.ndarray:
    """(T,) height of the lowest point of either foot: each contact joint's height less its
    resting height."""
    return (joints[:, CONTACT_JOINTS, 1] - rest_heights(skeleton)).min(axis=1)


def estimate_floor(joints: np.ndarray, skeleton: Skeleton | None = None) -> float:
    """Where the feet stand: a low percentile of the lowest foot, so a few frames that
    sink through the floor do not lift the whole clip, and jumps do not lower it."""
    return float(np.percentile(ground_level(joints, skeleton), 10))


def joint_speeds(positions: np.ndarray, fps: float) -> np.ndarray:
    """(T, K) speeds in m/s by central differences (one-sided at the ends)."""
    if len(positions) < 2:
        return np.zeros(positions.shape[:-1])
    return np.linalg.norm(np.gradient(positions, axis=0), axis=-1) * fps


def body_speed(joints: np.ndarray, fps: float, window: float = 0.5) -> np.ndarray:
    """(T,) the pelvis's speed over the floor, averaged over `window` seconds: the body's
    travel, not the sway of a single step."""
    if len(joints) < 2:
        return np.zeros(len(joints))
    speed = joint_speeds(joints[:, :1] * [1.0, 0.0, 1.0], fps)[:, 0]
    r = max(1, int(round(window * fps / 2)))
    padded = np.pad(speed, r, mode="edge")
    return np.convolve(padded, np.full(2 * r + 1, 1.0 / (2 * r + 1)), mode="valid")


def spans(column: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) frame ranges where a boolean column is true."""
    c = np.concatenate([[False], np.asarray(column, dtype=bool), [False]])
    edges = np.flatnonzero(c[1:] != c[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]


def _tidy(column: np.ndarray, min_span: int, min_gap: int) -> np.ndarray:
    out = column.copy()
    runs = spans(out)
    for (_, e0), (s1, _) in zip(runs[:-1], runs[1:]):
        if s1 - e0 < min_gap:
            out[e0:s1] = True
    for s, e in spans(out):
        if e - s < min_span:
            out[s:e] = False
    return out


def detect_contacts(joints, fps: float, skeleton: Skeleton | None = None,
                    config: ContactConfig | None = None, floor: float = 0.0) -> np.ndarray:
    """(T, 4) booleans in CONTACT_NAMES order from world joints (T, 24, 3)."""
    cfg = config or ContactConfig()
    j = np.asarray(joints, dtype=np.float64)
    pos = j[:, CONTACT_JOINTS]
    height = pos[..., 1] - floor - rest_heights(skeleton)
    speed = joint_speeds(pos, fps)
    body = body_speed(j, fps)[:, None]
    swinging = speed > 2.0 * speed[:, list(CONTACT_MIRROR)] + 0.2  # than the other foot's joint
    touch = (height < cfg.touch_height) & (speed < cfg.touch_speed) & ~swinging
    on = ((height < cfg.height_on) & (speed < cfg.speed_on + cfg.body_on * body)) | touch
    stay = ((height < cfg.height_off) & (speed < cfg.speed_off + cfg.body_off * body)) | touch
    out = np.zeros(on.shape, dtype=bool)
    state = np.zeros(4, dtype=bool)
    lowest = np.zeros(4)
    # a heel leaves the floor while its toe pushes off: it ends as soon as it rises
    lift_off = np.array([cfg.lift_off, np.inf, cfg.lift_off, np.inf])
    for t in range(len(j)):
        lowest = np.where(state, np.minimum(lowest, height[t]), height[t])
        state = np.where(state, stay[t] & (height[t] < lowest + lift_off), on[t])
        out[t] = state
    min_span = max(1, int(round(cfg.min_span * fps)))
    min_gap = max(1, int(round(cfg.min_gap * fps)))
    replant = max(1, int(round(cfg.replant * fps)))
    for k in range(4):
        out[:, k] = _tidy(out[:, k], min_span, min_gap)
        out[:, k] = _split_drifting(out[:, k], pos[:, k, ::2], cfg.max_drift, replant, min_span)
    return out


def _split_drifting(column: np.ndarray, floor_xz: np.ndarray, max_drift: float, replant: int,
                    min_span: int) -> np.ndarray:
    """Contact spans cut where the joint has moved more than `max_drift` over the floor
    (floor_xz (T,2)) from where it was planted; it plants again `replant` frames later.
    Pieces shorter than `min_span` are dropped."""
    out = column.copy()
    for s, e in spans(column):
        start = s
        while start < e:
            far = np.flatnonzero(np.linalg.norm(floor_xz[start:e] - floor_xz[start], axis=-1) > max_drift)
            cut = start + int(far[0]) if len(far) else e
            if cut - start < min_span:
                out[start:cut] = False
            out[cut:min(cut + replant, e)] = False  # never into the next span
            start = cut + replant
    return out


def resample_contacts(contacts: np.ndarray, fps: float, times) -> np.ndarray:
    """Contacts of a clip at `fps` looked up at other instants (seconds): nearest frame."""
    c = np.asarray(contacts, dtype=bool)
    idx = np.clip(np.round(np.asarray(times, dtype=np.float64) * fps).astype(int), 0, len(c) - 1)
    return c[idx]
