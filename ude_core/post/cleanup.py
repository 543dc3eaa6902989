"""Feet that stay planted: foot locking, two-bone leg IK and grounding.

`plant_feet` takes a motion (any skeleton, e.g. a user's rig measured in SMPL axes) and:

1. grounds it: the clip moves up or down so its feet stand on y = 0 (contacts.estimate_floor);
2. finds the contacts (contacts.detect_contacts), unless they are given;
3. gives every contact span one fixed target: the heel (ankle joint) at its mean place over
   the span, lowered until the foot touches the floor; the toe at its mean place, on the
   floor (either within `touch` of it, where a real planted foot stands). Where heel and
   toe spans overlap the later target is moved onto the sphere of foot length around the
   earlier one, so both can hold at once;
4. per frame, the ankle goes to its heel target, or where the toe target puts it when only
   the toe is down (the foot keeps its generated orientation and pivots about the toe),
   blended in and out over `blend` seconds with a smoothstep; a foot that would go under
   the floor is lifted onto it, and a stepping foot's toe clears the floor through its
   swing (`swing_clearance`);
5. where a locked leg could not reach, the pelvis moves just enough (smoothed): over the
   floor only as far as a leg crouched by `max_drop` still could not reach (a generated
   body gliding over feet that stand still is held back), then down; a swinging foot
   follows the pelvis over the floor, not down;
6. each leg is solved with an analytic two-bone IK (hip, knee, ankle): bone lengths are
   kept, the knee bends in the plane it bent in before, and near full stretch the reach is
   softened relative to the generated leg, so the knee never snaps straight. With heel and
   toe both locked the foot turns the least it must to put the toe on its target.

Frames that need none of this keep their generated poses exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..motion import rotations as rot
from ..motion.contacts import (LEGS, ContactConfig, detect_contacts, estimate_floor,
                       ground_level, heel_height, spans)
from ..motion.skeleton import Skeleton, forward_kinematics


@dataclass(frozen=True)
class CleanupConfig:
    contacts: ContactConfig = field(default_factory=ContactConfig)
    blend: float = 0.25  # seconds to blend into and out of a lock
    ground: bool = True  # move the clip onto the floor first
    soft: float = 0.02  # fraction of the leg's reach over which IK softens near full stretch
    max_drop: float = 0.10  # metres the pelvis may be lowered to let a locked foot reach
    # Real planted toes stand about a centimetre above the floor (the joint is inside the
    # foot): a lock keeps a foot that near the floor at its own height.
    touch: float = 0.01
    clearance: float = 0.1  # the toe's least height mid-swing, as a fraction of the step's length
    max_clearance: float = 0.12  # metres
    max_swing: float = 0.8  # seconds: a longer time off the floor is no step's swing


# --- small vector helpers (batched over the leading axis) --------------------------------

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1, keepdims=True)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,3,3): the smallest rotations turning directions a (N,3) onto b (N,3)."""
    a, b = _unit(a), _unit(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.arctan2(s, _dot(a, b))
    # opposite directions: half a turn about any perpendicular axis
    perp = _unit(np.cross(a, np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])))
    axis = np.where(s > 1e-9, axis / np.maximum(s, 1e-12), perp * (_dot(a, b) < 0))
    return rot.axis_angle_to_matrix(axis * angle)


def _frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,3,3) orthonormal frame with columns a, b (made perpendicular to a), a x b."""
    a = _unit(a)
    b = _unit(b - _dot(b, a) * a)
    return np.stack([a, b, np.cross(a, b)], axis=-1)


def _widen(x: np.ndarray, radius: int) -> np.ndarray:
    """Running maximum over 2 * radius + 1 frames (numpy only: the add-on runs this in
    Blender, whose Python has no scipy)."""
    padded = np.pad(x, radius, mode="edge")
    return np.max([padded[i:i + len(x)] for i in range(2 * radius + 1)], axis=0)


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing, edges held."""
    r = max(1, int(np.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    return np.convolve(np.pad(x, r, mode="edge"), k / k.sum(), mode="valid")


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# --- two-bone IK ----------------------------------------------------------------------------

def bend_normal(hip, knee, ankle, hinge) -> np.ndarray:
    """Normal of the plane the leg bends in, hip->knee x knee->ankle. `hinge` (the knee's
    world X axis) takes over smoothly as the leg straightens, where the cross product
    loses its direction."""
    thigh, shin = knee - hip, ankle - knee
    scale = np.linalg.norm(thigh, axis=-1, keepdims=True) * np.linalg.norm(shin, axis=-1, keepdims=True)
    return _unit(np.cross(thigh, shin) + 0.05 * scale * _unit(hinge))


def two_bone_ik(hip, knee, ankle, target, hinge, soft: float = 0.02):
    """Rotations that put the ankle on `target`, all (N,3) world positions.

    Returns (q_thigh, q_shin) (N,3,3): the new world rotation of the hip joint is
    q_thigh @ old, of the knee joint q_shin @ q_thigh @ old. Bone lengths are kept; the
    knee stays in the plane through hip and target nearest its old bend plane. Past
    (1 - soft) of full reach the extra distance is compressed exponentially, measured
    from the generated leg's own stretch, so a leg already straight is left as it was.
    """
    l1 = np.linalg.norm(knee - hip, axis=-1)
    l2 = np.linalg.norm(ankle - knee, axis=-1)
    reach = l1 + l2
    d_old = np.linalg.norm(ankle - hip, axis=-1)
    to = target - hip
    d = np.maximum(np.linalg.norm(to, axis=-1), np.abs(l1 - l2) + 1e-6)
    u = _unit(to)

    knee_s = reach * soft

    def squash(x):
        start = reach - knee_s
        return np.where(x > start, reach - knee_s * np.exp(-(x - start) / np.maximum(knee_s, 1e-9)), x)

    d_eff = np.where(d > d_old, np.minimum(d_old + squash(d) - squash(d_old), d), d)
    d_eff = np.minimum(d_eff, reach * (1 - 1e-7))

    n_old = bend_normal(hip, knee, ankle, hinge)
    n = _unit(n_old - _dot(n_old, u) * u)
    cos_a = np.clip((l1 ** 2 + d_eff ** 2 - l2 ** 2) / (2 * l1 * d_eff), -1.0, 1.0)
    sin_a = np.sqrt(1 - cos_a ** 2)
    knee_new = hip + l1[:, None] * (cos_a[:, None] * u + sin_a[:, None] * np.cross(u, n))
    ankle_new = hip + d_eff[:, None] * u

    q_thigh = _frame(knee_new - hip, n) @ np.swapaxes(_frame(knee - hip, n_old), -1, -2)
    shin = (q_thigh @ (ankle - knee)[..., None])[..., 0]
    q_shin = rotation_between(shin, ankle_new - knee_new)
    return q_thigh, q_shin


# --- targets ----------------------------------------------------------------------------------

def _weights(column: np.ndarray, blend: int) -> tuple[list[tuple[int, int]], np.ndarray]:
    """Spans of a contact column and (S, T) lock weights: 1 inside, smoothstep ramps of
    `blend` frames on either side."""
    t = np.arange(len(column))
    runs = spans(column)
    w = np.zeros((len(runs), len(column)))
    for i, (s, e) in enumerate(runs):
        if blend > 0:
            before = smoothstep((t - (s - blend - 1)) / (blend + 1))
            after = smoothstep(((e - 1 + blend + 1) - t) / (blend + 1))
            w[i] = np.minimum(before, after)
        w[i, s:e] = 1.0
    return runs, w


def _offsets(column: np.ndarray, targets, orig: np.ndarray, blend: int):
    """Per frame, the correction (T,3) that takes a joint from `orig` to its locks, and
    the lock weight (T,). Inside a span the joint sits on the target; outside, the offset
    it had at the span's edge fades out with the weight, so the generated swing carries
    on under it and nothing jumps where the fades of two spans meet."""
    runs, w = _weights(column, blend)
    for i in range(len(runs)):  # a span's fade never reaches into the next span
        for k, (s, e) in enumerate(runs):
            if k != i:
                w[i, s:e] = 0.0
    delta = np.zeros_like(orig)
    t = np.arange(len(orig))
    for (s, e), target, wi in zip(runs, targets, w):
        edge = np.clip(t, s, e - 1)
        delta += wi[:, None] * (target - orig[edge])
    # Outside its spans the fade may lift the joint, never lower it: a foot eased down to
    # the floor while it still travels skims along it, a slide the eye sees (GMD's skating
    # ratio of generated walks after the clean-up: 0.188 with the lowering, 0.149 without).
    free = ~np.asarray(column, dtype=bool)
    delta[free, 1] = np.maximum(delta[free, 1], 0.0)
    return delta, np.minimum(w.sum(axis=0), 1.0)


def _on_sphere(anchor: np.ndarray, point: np.ndarray, radius: float) -> np.ndarray:
    """`point` moved horizontally, keeping its height, onto the sphere about `anchor`."""
    dy = point[1] - anchor[1]
    if abs(dy) >= radius:
        return point
    flat = point - anchor
    flat[1] = 0.0
    norm = np.linalg.norm(flat)
    if norm < 1e-9:
        return point
    out = anchor + flat / norm * np.sqrt(radius ** 2 - dy ** 2)
    out[1] = point[1]
    return out


def _foot_targets(j: np.ndarray, contacts: np.ndarray, foot: int, foot_length: float,
                  rest_heel: float, ground: np.ndarray, touch: float):
    """One fixed target per heel span and per toe span of one foot (lists of (3,))."""
    ankle, toe = LEGS[foot][2], LEGS[foot][3]
    heel_spans = spans(contacts[:, 2 * foot])
    toe_spans = spans(contacts[:, 2 * foot + 1])
    heel_t = []
    for s, e in heel_spans:
        p = j[s:e, ankle].mean(axis=0)
        # the foot's lowest point during the span goes onto the floor, or within `touch` of it
        p[1] = max(p[1] - max(float(np.median(ground[s:e])) - touch, 0.0), rest_heel)
        heel_t.append(p)
    toe_t = []
    for s, e in toe_spans:
        p = j[s:e, toe].mean(axis=0)
        p[1] = min(max(p[1], 0.0), touch)
        toe_t.append(p)
    # overlapping heel and toe locks must agree on the foot's length
    for i, (s, e) in enumerate(toe_spans):
        overlap = [k for k, (hs, he) in enumerate(heel_spans) if hs < e and s < he]
        if not overlap:
            continue
        first = overlap[0]
        if heel_spans[first][0] <= s:
            toe_t[i] = _on_sphere(heel_t[first], toe_t[i], foot_length)
            rest = overlap[1:]
        else:
            rest = overlap
        for k in rest:
            heel_t[k] = _on_sphere(toe_t[i], heel_t[k], foot_length)
    return heel_t, toe_t


def swing_clearance(down: np.ndarray, toe: np.ndarray, fps: float, cfg: CleanupConfig) -> np.ndarray:
    """(T,) the least height of the toe while a foot swings from one contact to its next:
    h * sin(pi * phase) over the swing, so it leaves and lands on the floor, with h the
    fraction `cfg.clearance` of the toe's travel over the floor in that swing (real gait:
    about a tenth of the stride), at most `cfg.max_clearance`. A decoded foot often drags
    its toe along the floor through the swing, a shuffle the eye reads as sliding; a short
    step keeps a low swing. Swings longer than `cfg.max_swing` seconds (a hop, a dance
    figure) and the ends of the clip are left alone."""
    clear = np.zeros(len(down))
    if cfg.clearance <= 0:
        return clear
    runs = spans(down)
    for (_, e0), (s1, _) in zip(runs[:-1], runs[1:]):
        if 2 <= s1 - e0 <= cfg.max_swing * fps:
            travel = float(np.linalg.norm(np.diff(toe[e0 - 1:s1 + 1, [0, 2]], axis=0), axis=-1).sum())
            height = min(cfg.clearance * travel, cfg.max_clearance)
            clear[e0:s1] = height * np.sin(np.pi * (np.arange(e0, s1) - e0 + 1) / (s1 - e0 + 1))
    return clear


# --- the whole clean-up ----------------------------------------------------------------------

def plant_feet(poses, trans, fps: float, skeleton: Skeleton | None = None,
               contacts: np.ndarray | None = None, config: CleanupConfig | None = None):
    """Locked, grounded legs. poses (T,24,3) axis-angle, trans (T,3) pelvis positions.

    Returns (poses, trans, contacts): float64 arrays and the (T,4) contacts used.
    """
    cfg = config or CleanupConfig()
    skeleton = skeleton or Skeleton()
    poses = np.array(poses, dtype=np.float64).reshape(-1, 24, 3)
    trans = np.array(trans, dtype=np.float64).reshape(-1, 3)
    local = rot.axis_angle_to_matrix(poses)
    offsets = np.asarray(skeleton.offsets, dtype=np.float64)
    j, world = forward_kinematics(local, trans, offsets, skeleton.parents)
    if cfg.ground:
        lift = -estimate_floor(j, skeleton)
        trans[:, 1] += lift
        j = j.copy()
        j[..., 1] += lift
    if contacts is None:
        contacts = detect_contacts(j, fps, skeleton, cfg.contacts)
    contacts = np.asarray(contacts, dtype=bool)
    n = len(poses)
    blend = int(round(cfg.blend * fps))
    rest_heel = heel_height(skeleton)
    ground = ground_level(j, skeleton)

    # desired ankle position and foot turn per leg -----------------------------------------
    plans = []
    for foot, (hip, knee, ankle, toe) in enumerate(LEGS):
        foot_length = float(np.linalg.norm(offsets[toe]))
        ht, tt = _foot_targets(j, contacts, foot, foot_length, rest_heel, ground, cfg.touch)
        heel_d, heel_w = _offsets(contacts[:, 2 * foot], ht, j[:, ankle], blend)
        toe_d, toe_w = _offsets(contacts[:, 2 * foot + 1], tt, j[:, toe], blend)
        toe_p = j[:, toe] + toe_d
        foot_vec = j[:, toe] - j[:, ankle]  # the generated foot, world axes
        a = j[:, ankle] + (1.0 - heel_w)[:, None] * toe_d + heel_d
        # a locked toe holds the ankle at one foot length, even while the heel blends
        on_sphere = toe_p + foot_length * _unit(a - toe_p)
        toe_down = contacts[:, 2 * foot + 1]
        hold = np.where(toe_down, 1.0, toe_w * (1.0 - heel_w))  # a locked heel wins in a toe's fade
        a = a + hold[:, None] * (on_sphere - a)
        plans.append((a, foot_vec, toe_p, toe_w, heel_w, np.maximum(heel_w, toe_w), toe_down))

    # move the pelvis where a locked leg cannot reach ------------------------------------
    # First over the floor, only as far as a leg crouched by max_drop could not reach (a
    # generated body that glides while its feet stand still is held back), then down.
    root_r = world[:, 0]
    hips, allowed = [], []
    for hip, knee, ankle, _ in LEGS:
        r = np.linalg.norm(offsets[knee]) + np.linalg.norm(offsets[ankle])
        hip_rest = (root_r @ offsets[hip][:, None])[..., 0]
        d_old = np.linalg.norm(j[:, ankle] - trans - hip_rest, axis=-1)
        hips.append(hip_rest)
        allowed.append(np.minimum(np.maximum(d_old, r * (1 - cfg.soft)), r * (1 - 1e-4)))
    width = max(blend, 1)
    shift = np.zeros((n, 3))
    for rough in (True, False):
        need = np.zeros((n, 3))
        for foot in range(2):
            a, _, _, _, _, weight, _ = plans[foot]
            diff = a - (trans + shift + hips[foot])
            flat = diff * [1.0, 0.0, 1.0]
            dist = np.linalg.norm(flat, axis=-1)
            dy = np.maximum(-diff[:, 1] - cfg.max_drop, 0.0)
            room = np.sqrt(np.maximum(allowed[foot] ** 2 - dy ** 2, 0.0))
            excess = np.where(weight > 0, np.maximum(dist - room, 0.0), 0.0)
            need += excess[:, None] * _unit(flat)
        if rough and need.any():  # smooth it, and come back for what smoothing left out
            need = np.stack([_smooth(need[:, k], width) for k in range(3)], axis=-1)
        shift += need
    drop = np.zeros(n)
    for foot in range(2):
        a, _, _, _, _, weight, _ = plans[foot]
        diff = trans + shift + hips[foot] - a
        flat2 = diff[:, 0] ** 2 + diff[:, 2] ** 2
        need = diff[:, 1] - np.sqrt(np.maximum(allowed[foot] ** 2 - flat2, 0.0))
        drop = np.maximum(drop, np.where(weight > 0, np.clip(need, 0.0, cfg.max_drop), 0.0))
    if drop.any():
        # widen, then smooth, but never less than needed (smoothing undershoots a peak)
        drop = np.maximum(_smooth(_widen(drop, width), width / 2.0), drop)
        drop = np.where(drop > 1e-6, drop, 0.0)
    shift[:, 1] -= drop
    if np.abs(shift).max() > 0:
        trans += shift
        j, world = forward_kinematics(local, trans, offsets, skeleton.parents)

    # solve the legs ------------------------------------------------------------------------
    new_local = local.copy()
    for foot, (hip, knee, ankle, toe) in enumerate(LEGS):
        a, foot_vec, toe_p, toe_w, heel_w, weight, toe_down = plans[foot]
        a = a.copy()
        # the free part of the leg goes with the pelvis over the floor, not down: a lowered
        # pelvis must not drag a swinging foot along the floor
        a += (1.0 - weight)[:, None] * shift * [1.0, 0.0, 1.0]
        # no sinking: a foot whose toe or heel would go under the floor is lifted onto it
        # (a fully locked toe is on the floor already, and its ankle must stay a foot away),
        # and a stepping foot's toe clears the floor (swing_clearance)
        toe_y = (1.0 - toe_w) * (a[:, 1] + foot_vec[:, 1]) + toe_w * toe_p[:, 1]
        clear = swing_clearance(contacts[:, 2 * foot] | toe_down, j[:, toe], fps, cfg)
        lift = np.where(~toe_down, np.maximum(0.0, np.maximum(clear - toe_y, rest_heel - a[:, 1])), 0.0)
        lift *= 1.0 - heel_w  # a locked heel stays; its toe is turned up instead
        a[:, 1] += lift
        toe_p = toe_p.copy()
        toe_p[:, 1] += lift
        toe_nat = a + foot_vec
        toe_des = toe_nat + toe_w[:, None] * (toe_p - toe_nat)
        toe_des[:, 1] = np.maximum(toe_des[:, 1], 0.0)
        turn = rotation_between(toe_nat - a, toe_des - a)
        moved = (np.linalg.norm(a - j[:, ankle], axis=-1) > 1e-7) | (
            np.linalg.norm(toe_des - toe_nat, axis=-1) > 1e-7)
        if not moved.any():
            continue
        f = np.flatnonzero(moved)
        hinge = world[f, knee][:, :, 0]
        q1, q2 = two_bone_ik(j[f, hip], j[f, knee], j[f, ankle], a[f], hinge, cfg.soft)
        hip_w = q1 @ world[f, hip]
        knee_w = q2 @ q1 @ world[f, knee]
        foot_w = turn[f] @ world[f, ankle]
        parent_w = world[f, skeleton.parents[hip]]
        new_local[f, hip] = np.swapaxes(parent_w, -1, -2) @ hip_w
        new_local[f, knee] = np.swapaxes(hip_w, -1, -2) @ knee_w
        new_local[f, ankle] = np.swapaxes(knee_w, -1, -2) @ foot_w
    out = poses.copy()
    changed = np.abs(new_local - local).max(axis=(-1, -2)) > 0
    out[changed] = rot.matrix_to_axis_angle(new_local[changed])
    return out, trans, contacts


def clean_motion(motion, skeleton: Skeleton | None = None, config: CleanupConfig | None = None):
    """A new Motion with planted feet and its `contacts` filled in (see plant_feet)."""
    poses, trans, contacts = plant_feet(motion.poses, motion.trans, motion.fps, skeleton,
                                        motion.contacts, config)
    return replace(motion, poses=poses.astype(np.float32), trans=trans.astype(np.float32),
                   contacts=contacts)
