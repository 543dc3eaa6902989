"""Motion metrics, pure numpy on world joint positions (T, 24, 3), metres, Y up: the
AIST++ (Li et al., FACT, ICCV 2021) and Bailando (Siyao et al., CVPR 2022) definitions for
the dance metrics, the UDE paper's protocol for text retrieval.

- `kinetic_features` (72): per joint, horizontal kinetic energy (mean |v_xz|^2), vertical
  kinetic energy (mean v_y^2) and energy expenditure (mean |a|), in m^2/s^2 and m/s^2 at
  the motion's own frame rate (the project's motion is 20 fps).
- `geometric_features` (32): boolean relations between joints in the spirit of Müller et
  al.'s motion-retrieval features (in front of / beside planes, bent angles, raised, fast,
  moving towards a direction), each averaged over the frames, so every entry is in [0, 1].
  Thresholds are multiples of the body's own humerus, shoulder and hip widths, speeds
  are per second, so the features do not depend on body size or frame rate.
- `fid`: both sets normalised by the *real* set's mean and std, then the Fréchet
  distance of the two Gaussian fits (real part of scipy's sqrtm). `diversity`: mean
  pairwise Euclidean distance of the generated set after the same normalisation.
- `motion_beats`: local minima of the mean joint speed smoothed with a Gaussian (sigma 5
  frames). `beat_align_score`: mean over music beats of exp(-d^2 / (2 * 3^2)), d the
  distance in frames to the nearest motion beat. `music_beat_align_score` does it
  at the music's 60 fps (the rate of the AIST++/Bailando definition) by interpolating
  20 fps joints to 60 fps, so sigma 3 means 50 ms as in the papers.
- `position_errors`: APE (mean joint position error) and AVE (mean joint velocity error,
  m/s) for all joints and the root; also TEMOS's average variance error.
- `retrieval_candidates` / `retrieval_accuracy`: the 61-text protocol; Top-k from
  similarities whose column 0 is the true text.
- `foot_metrics`: foot skate (mean horizontal speed of a contact joint while in contact,
  and the share of contact frames sliding faster than 2 cm/s), floor penetration (how far
  the lowest point of the feet is under y = 0) and float (how far above it while a foot
  is in contact), on world joints (not canonical ones: they need the floor). Contacts are
  `ude_core.motion.contacts.detect_contacts` on the motion, measured from where its feet stand.

`canonical_joints` is applied to every motion first: the first frame faces +Z and the
first frame's root is subtracted, so ground truth and generated motion share one frame.
"""

from __future__ import annotations

import numpy as np

from ude_core.errors import UDEError
from ude_core.motion.beats import check_joints, resample_joints


# SMPL joints used by the geometric relations
(PELVIS, L_HIP, R_HIP, SPINE1, L_KNEE, R_KNEE, SPINE2, L_ANKLE, R_ANKLE, SPINE3, L_FOOT, R_FOOT,
 NECK, L_COLLAR, R_COLLAR, HEAD, L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW, L_WRIST, R_WRIST,
 L_HAND, R_HAND) = range(24)
# Pseudo-joints appended to every frame so fixed directions read like joints:
# the origin, a point one metre up, and the floor (lowest joint of the whole motion).
ORIGIN, UP, FLOOR = 24, 25, 26


def canonical_joints(joints) -> np.ndarray:
    """Turn about +Y so the first frame faces +Z, then subtract the first frame's root."""
    j = check_joints(joints)
    across = j[0, L_HIP] - j[0, R_HIP] + j[0, L_SHOULDER] - j[0, R_SHOULDER]  # towards the body's left
    yaw = np.arctan2(across[2], across[0])
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # takes `across` onto +X
    return (j - j[0, PELVIS]) @ turn.T


# --- kinetic features ----------------------------------------------------------------------

def kinetic_features(joints, fps: float) -> np.ndarray:
    """(72,): for each joint (joint-major) horizontal KE, vertical KE, energy expenditure."""
    j = check_joints(joints)
    out = np.zeros((24, 3))
    if len(j) >= 2:
        v = np.diff(j, axis=0) * fps
        out[:, 0] = (v[..., 0] ** 2 + v[..., 2] ** 2).mean(0)
        out[:, 1] = (v[..., 1] ** 2).mean(0)
    if len(j) >= 3:
        a = np.diff(j, n=2, axis=0) * fps * fps
        out[:, 2] = np.linalg.norm(a, axis=-1).mean(0)
    return out.reshape(-1)


# --- geometric features --------------------------------------------------------------------
# (name, relation, joints, threshold, unit). Relations, per frame:
#   plane  (a, b, c, p): p's signed distance from the plane through a, b, c (normal (b-a)x(c-a)) > t
#   nplane (a, b, c, p): p's signed distance from the plane through c with normal b-a > t
#   angle  (a, b, c, d): the angle between b-a and d-c lies in [t0, t1] degrees
#   far    (p, q):       |p - q| > t
#   fast   (p,):         speed of p > t per second
#   move   (a, b, c, p): velocity of p relative to c along the normal of plane (a, b, c) > t per second
#   nmove  (a, b, c, p): velocity of p relative to c along b-a > t per second
# Units: hl humerus length, sw shoulder width, hw hip width (measured on frame 0), deg, m.
# Facing +Z with +X to the left, (b-a)x(c-a) of (R_Hip, L_Hip, Neck) points forward.
GEOMETRIC_FEATURES = (
    ("l_wrist_in_front", "plane", (R_HIP, L_HIP, NECK, L_WRIST), 0.2, "hl"),
    ("r_wrist_in_front", "plane", (R_HIP, L_HIP, NECK, R_WRIST), 0.2, "hl"),
    ("l_wrist_above_head", "nplane", (NECK, HEAD, HEAD, L_WRIST), 0.0, "hl"),
    ("r_wrist_above_head", "nplane", (NECK, HEAD, HEAD, R_WRIST), 0.0, "hl"),
    ("l_wrist_out_sideways", "nplane", (R_SHOULDER, L_SHOULDER, L_SHOULDER, L_WRIST), 0.5, "hl"),
    ("r_wrist_out_sideways", "nplane", (L_SHOULDER, R_SHOULDER, R_SHOULDER, R_WRIST), 0.5, "hl"),
    ("l_elbow_bent", "angle", (L_ELBOW, L_SHOULDER, L_ELBOW, L_WRIST), (0.0, 110.0), "deg"),
    ("r_elbow_bent", "angle", (R_ELBOW, R_SHOULDER, R_ELBOW, R_WRIST), (0.0, 110.0), "deg"),
    ("hands_far_apart", "far", (L_WRIST, R_WRIST), 2.5, "sw"),
    ("l_wrist_moving_up", "nmove", (PELVIS, NECK, PELVIS, L_WRIST), 1.4, "hl"),
    ("r_wrist_moving_up", "nmove", (PELVIS, NECK, PELVIS, R_WRIST), 1.4, "hl"),
    ("l_wrist_fast", "fast", (L_WRIST,), 2.5, "hl"),
    ("r_wrist_fast", "fast", (R_WRIST,), 2.5, "hl"),
    ("l_wrist_moving_forward", "move", (R_HIP, L_HIP, NECK, L_WRIST), 1.4, "hl"),
    ("r_wrist_moving_forward", "move", (R_HIP, L_HIP, NECK, R_WRIST), 1.4, "hl"),
    ("hands_moving_apart", "nmove", (R_WRIST, L_WRIST, R_WRIST, L_WRIST), 1.4, "hl"),
    ("l_upper_arm_raised", "angle", (NECK, PELVIS, L_SHOULDER, L_ELBOW), (25.0, 180.0), "deg"),
    ("r_upper_arm_raised", "angle", (NECK, PELVIS, R_SHOULDER, R_ELBOW), (25.0, 180.0), "deg"),
    ("l_knee_bent", "angle", (L_KNEE, L_HIP, L_KNEE, L_ANKLE), (0.0, 110.0), "deg"),
    ("r_knee_bent", "angle", (R_KNEE, R_HIP, R_KNEE, R_ANKLE), (0.0, 110.0), "deg"),
    ("l_thigh_raised", "angle", (NECK, PELVIS, L_HIP, L_KNEE), (50.0, 180.0), "deg"),
    ("r_thigh_raised", "angle", (NECK, PELVIS, R_HIP, R_KNEE), (50.0, 180.0), "deg"),
    ("l_ankle_in_front", "plane", (R_HIP, L_HIP, NECK, L_ANKLE), 0.38, "hl"),
    ("r_ankle_in_front", "plane", (R_HIP, L_HIP, NECK, R_ANKLE), 0.38, "hl"),
    ("l_ankle_lifted", "nplane", (ORIGIN, UP, FLOOR, L_ANKLE), 0.8, "hl"),
    ("r_ankle_lifted", "nplane", (ORIGIN, UP, FLOOR, R_ANKLE), 0.8, "hl"),
    ("feet_wide_apart", "nplane", (R_HIP, L_HIP, R_ANKLE, L_ANKLE), 2.1, "hw"),
    ("l_ankle_fast", "fast", (L_ANKLE,), 2.5, "hl"),
    ("r_ankle_fast", "fast", (R_ANKLE,), 2.5, "hl"),
    ("torso_tilted", "angle", (PELVIS, NECK, ORIGIN, UP), (30.0, 180.0), "deg"),
    ("root_fast", "fast", (PELVIS,), 2.3, "hl"),
    ("root_moving_up", "nmove", (ORIGIN, UP, ORIGIN, PELVIS), 1.0, "hl"),
)
GEOMETRIC_NAMES = tuple(f[0] for f in GEOMETRIC_FEATURES)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def geometric_relations(joints, fps: float) -> np.ndarray:
    """(T, 32) booleans, one column per entry of GEOMETRIC_FEATURES."""
    j = check_joints(joints)
    t = len(j)
    extra = np.zeros((t, 3, 3))
    extra[:, 1, 1] = 1.0
    extra[:, 2, 1] = j[..., 1].min()
    p = np.concatenate([j, extra], axis=1)
    vel = np.gradient(p, axis=0) * fps if t >= 2 else np.zeros_like(p)
    scale = {"hl": np.linalg.norm(j[0, L_SHOULDER] - j[0, L_ELBOW]),
             "sw": np.linalg.norm(j[0, L_SHOULDER] - j[0, R_SHOULDER]),
             "hw": np.linalg.norm(j[0, L_HIP] - j[0, R_HIP]), "m": 1.0, "deg": 1.0}
    out = np.zeros((t, len(GEOMETRIC_FEATURES)), dtype=bool)
    for k, (_, kind, idx, thr, unit) in enumerate(GEOMETRIC_FEATURES):
        if kind == "angle":
            a, b, c, d = (p[:, i] for i in idx)
            cos = np.sum(_unit(b - a) * _unit(d - c), axis=-1)
            angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            out[:, k] = (angle >= thr[0]) & (angle <= thr[1])
            continue
        thr = thr * scale[unit]
        if kind == "plane":
            a, b, c, q = (p[:, i] for i in idx)
            out[:, k] = np.sum(_unit(np.cross(b - a, c - a)) * (q - a), axis=-1) > thr
        elif kind == "nplane":
            a, b, c, q = (p[:, i] for i in idx)
            out[:, k] = np.sum(_unit(b - a) * (q - c), axis=-1) > thr
        elif kind == "far":
            out[:, k] = np.linalg.norm(p[:, idx[0]] - p[:, idx[1]], axis=-1) > thr
        elif kind == "fast":
            out[:, k] = np.linalg.norm(vel[:, idx[0]], axis=-1) > thr
        elif kind in ("move", "nmove"):
            a, b, c, q = (p[:, i] for i in idx)
            direction = _unit(np.cross(b - a, c - a)) if kind == "move" else _unit(b - a)
            out[:, k] = np.sum(direction * (vel[:, idx[3]] - vel[:, idx[2]]), axis=-1) > thr
        else:  # a typo in the table above
            raise AssertionError(kind)
    return out


def geometric_features(joints, fps: float) -> np.ndarray:
    """(32,) fraction of frames in which each relation holds."""
    return geometric_relations(joints, fps).mean(axis=0)


# --- distributions: FID and diversity ------------------------------------------------------

def _features(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise UDEError(f"{name} features must be a non-empty (N, D) array, got shape {x.shape}")
    return x


def normalise(real, generated) -> tuple[np.ndarray, np.ndarray]:
    """Both sets scaled by the real set's mean and std. A dimension the real set never
    varies in is left unscaled: dividing by a tiny std would let it swamp the others."""
    real, generated = _features(real, "real"), _features(generated, "generated")
    if real.shape[1] != generated.shape[1]:
        raise UDEError(f"feature sizes differ: real {real.shape[1]}, generated {generated.shape[1]}")
    mean, std = real.mean(0), real.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    return (real - mean) / std, (generated - mean) / std


def frechet_distance(a, b, eps: float = 1e-6) -> float:
    """Fréchet distance between Gaussian fits of two sample sets (N, D)."""
    import warnings

    import scipy.linalg

    a, b = _features(a, "first"), _features(b, "second")
    mu1, mu2 = a.mean(0), b.mean(0)
    s1 = np.atleast_2d(np.cov(a, rowvar=False)) if len(a) > 1 else np.zeros((a.shape[1],) * 2)
    s2 = np.atleast_2d(np.cov(b, rowvar=False)) if len(b) > 1 else np.zeros((b.shape[1],) * 2)
    with warnings.catch_warnings():
        # fewer samples than dimensions make the product singular; that is expected here
        warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
        covmean = scipy.linalg.sqrtm(s1 @ s2)
        if not np.isfinite(covmean).all():  # regularise, as FID code does
            offset = np.eye(len(s1)) * eps
            covmean = scipy.linalg.sqrtm((s1 + offset) @ (s2 + offset))
    covmean = np.real(covmean)
    d = float(np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean))
    return max(d, 0.0)  # rounding can take a true 0 slightly negative


def fid(real, generated) -> float:
    r, g = normalise(real, generated)
    return frechet_distance(r, g)


def mean_pairwise_distance(x) -> float:
    x = _features(x, "sample")
    if len(x) < 2:
        return 0.0
    sq = np.sum(x * x, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * x @ x.T, 0.0)
    iu = np.triu_indices(len(x), k=1)
    return float(np.sqrt(d2[iu]).mean())


def diversity(real, generated) -> float:
    """Mean pairwise distance of the generated features, normalised by the real set."""
    _, g = normalise(real, generated)
    return mean_pairwise_distance(g)


# --- reconstruction errors -----------------------------------------------------------------

def position_errors(gt, pred, fps: float) -> dict[str, float]:
    """APE / AVE against ground truth over the frames both have (canonical joints).

    ape, ape_root: mean joint / root position error (m); ave, ave_root: mean joint / root
    velocity error (m/s); avar, avar_root: TEMOS's average variance error (m^2), the
    distance between the per-joint variances over time.
    """
    g, p = check_joints(gt), check_joints(pred)
    n = min(len(g), len(p))
    g, p = g[:n], p[:n]
    pos = np.linalg.norm(g - p, axis=-1)
    if n >= 2:
        vel = np.linalg.norm(np.diff(g, axis=0) - np.diff(p, axis=0), axis=-1) * fps
    else:
        vel = np.zeros((1, 24))
    var = np.linalg.norm(g.var(axis=0) - p.var(axis=0), axis=-1)
    return {"ape": float(pos.mean()), "ape_root": float(pos[:, PELVIS].mean()),
            "ave": float(vel.mean()), "ave_root": float(vel[:, PELVIS].mean()),
            "avar": float(var.mean()), "avar_root": float(var[PELVIS])}


# --- retrieval -----------------------------------------------------------------------------

def retrieval_ranks(similarities) -> np.ndarray:
    """Rank (0 = best) of column 0, the true text, in each row; ties count against it."""
    s = np.asarray(similarities, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] < 1:
        raise UDEError(f"similarities must be (N, C) with the true text first, got {s.shape}")
    return np.sum(s[:, 1:] >= s[:, :1], axis=1)


def retrieval_accuracy(similarities, ks=(1, 5)) -> dict[int, float]:
    ranks = retrieval_ranks(similarities)
    return {k: float(np.mean(ranks < k)) if len(ranks) else float("nan") for k in ks}


def retrieval_candidates(true_index, excluded, pool_size: int, count: int, rng) -> np.ndarray:
    """(N, C) indices into a pool of distinct texts: column 0 each motion's own text, then
    C - 1 others drawn without replacement, none from its `excluded` set (all of its own
    texts). C = `count` (61 in the paper), or fewer when the pool is too small for every
    row; the caller reports the C it got."""
    true_index = np.asarray(true_index, dtype=np.int64).reshape(-1)
    if len(true_index) != len(excluded):
        raise UDEError("one excluded set per motion is needed")
    others = [np.setdiff1d(np.arange(pool_size), sorted(set(ex) | {int(t)}))
              for t, ex in zip(true_index, excluded)]
    k = min([count - 1] + [len(o) for o in others])
    out = np.zeros((len(true_index), k + 1), dtype=np.int64)
    out[:, 0] = true_index
    for i, o in enumerate(others):
        out[i, 1:] = rng.choice(o, size=k, replace=False)
    return out


# --- feet ----------------------------------------------------------------------------------

SKATE_SPEED = 0.02  # m/s: a planted foot moving faster than this slides
# The foot-skating ratio of GMD (Karunratanakul et al. 2023) and OmniControl: among the
# steps of 1/20 s in which a foot joint (ankle or toe) stays within 5 cm of the floor, the
# share in which it moves more than 2.5 cm over the floor.
SKATING_RATE = 20.0  # steps per second
SKATING_HEIGHT = 0.05  # metres above the floor
SKATING_STEP = 0.025  # metres over the floor per step


def skating_ratio(joints, fps: float, floor: float = 0.0) -> tuple[int, int]:
    """The foot-skating ratio's counts, (skating steps, steps near the floor), of world
    joints (T, 24, 3) at any frame rate (resampled to 20 fps first) with the floor at
    y = `floor`; counts, so that many clips pool into one ratio. Contacts play no part: it
    judges the feet as a viewer sees them, whatever any detector decided."""
    from ude_core.motion.contacts import CONTACT_JOINTS

    j = resample_joints(check_joints(joints), fps, SKATING_RATE)[:, CONTACT_JOINTS]
    near = (j[1:, :, 1] - floor < SKATING_HEIGHT) & (j[:-1, :, 1] - floor < SKATING_HEIGHT)
    step = np.linalg.norm(np.diff(j[..., [0, 2]], axis=0), axis=-1)
    return int((near & (step > SKATING_STEP)).sum()), int(near.sum())


def foot_metrics(joints, fps: float, contacts=None) -> dict[str, float]:
    """Foot contact quality of world joints (T, 24, 3), floor at y = 0.

    skate: mean horizontal speed (m/s) of heel and toe joints between consecutive frames
    both in contact; skate_share: share of those steps faster than SKATE_SPEED; penetration: mean
    depth (m) of the feet's lowest point under the floor over all frames; float: mean
    height (m) of that point above the floor over frames with a contact; contact_share:
    share of (frame, joint) pairs in contact. Contacts are detected (relative to the
    clip's own floor, so a floating clip still has them) unless given.
    """
    from ude_core.motion.contacts import CONTACT_JOINTS, detect_contacts, estimate_floor, ground_level

    j = check_joints(joints)
    c = detect_contacts(j, fps, floor=estimate_floor(j)) if contacts is None else np.asarray(contacts, bool)
    if c.shape != (len(j), 4):
        raise UDEError(f"contacts must have shape ({len(j)}, 4), got {c.shape}")
    feet = j[:, CONTACT_JOINTS]
    # speed between consecutive frames that are both in contact
    speed = np.linalg.norm(np.diff(feet[..., [0, 2]], axis=0), axis=-1) * fps
    both = c[1:] & c[:-1]
    ground = ground_level(j)
    any_contact = c.any(axis=1)
    return {
        "skate": float(speed[both].mean()) if both.any() else 0.0,
        "skate_share": float((speed[both] > SKATE_SPEED).mean()) if both.any() else 0.0,
        "penetration": float(np.maximum(-ground, 0.0).mean()),
        "float": float(np.maximum(ground[any_contact], 0.0).mean()) if any_contact.any() else 0.0,
        "contact_share": float(c.mean()),
    }
