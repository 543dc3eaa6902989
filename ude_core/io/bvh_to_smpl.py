"""Humanoid BVH <-> SMPL-24 Motion: bone-name detection, rest-pose alignment, conversion.

Retargeting (`bvh_to_motion`) works on world-space geometry, never on the names of
axes, so any rest pose (T-pose, A-pose, bones along local +X as in Bandai-Namco's
files, Z-up files) gives the same result:

1. Bones are found by name (CMU, cgspeed, Daz, Character Creator, Bandai-Namco,
   Mixamo, UE, Rigify, Biped, SMPL; case-insensitive, namespace prefixes dropped),
   the pelvis and chest by topology (the joints where the legs and the arms branch).
2. A reference pose is chosen: the file's rest pose if it is an upright human, else
   the frame that looks most like one (Bandai and Character Creator rests are not).
3. Axes: up is the mean head-above-pelvis direction of the clip snapped to an axis,
   left comes from the names, forward from the toes (a mirrored file gets a reflection).
   Units: the one of m / cm / mm / inch / CMU-ASF that gives a human-sized body.
4. For each SMPL joint j driven by source joint d, a constant rotation C_j maps SMPL's
   rest bone frame (bone direction + a secondary direction: the elbow/knee hinge axis,
   the across-body or up vector) onto the same frame built in the reference pose. Then
   W_j(t) = G_d(t) G_d(ref)^T C_j in world axes; a small swing makes the SMPL bone point
   exactly where the source bone points (this absorbs twist bones and in-between
   joints). Local rotations are W_parent^T W_j; SMPL joints with no source bone keep
   an identity local rotation. Only bone directions are copied (SMPL keeps its own
   bone lengths); Motion.trans is the source pelvis joint, in metres.

Where the reference is a frame of the clip, its pelvis is taken to be level and its
forearm twist to match SMPL's; that is the one guess in the method.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..motion import rotations as rot
from .bvh import BVH, dfs_order, read_bvh, write_bvh
from ..errors import UDEError
from ..motion.motion import Motion
from ..motion.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, Skeleton

J = {n: i for i, n in enumerate(JOINT_NAMES)}

# --- bone names ---------------------------------------------------------------------------

# Core words (lower case, side and separators removed) for each limb role.
_LIMB_WORDS = {
    "Hip": {"thigh", "upleg", "upperleg", "femur", "hip", "uleg", "legupper", "thighbone"},
    "Knee": {"knee", "shin", "calf", "leg", "lowerleg", "tibia", "lleg", "loleg", "leglower"},
    "Ankle": {"ankle", "foot"},
    "Foot": {"toe", "toes", "toebase", "ball", "toe0", "toe01", "foot"},
    "Collar": {"collar", "clavicle", "shoulder"},
    "Shoulder": {"shoulder", "upperarm", "arm", "shldr", "humerus", "uparm", "armupper"},
    "Elbow": {"elbow", "forearm", "lowerarm", "radius", "loarm", "armlower"},
    "Wrist": {"wrist", "hand"},
    "Hand": {"hand"},
}
_ALL_LIMB_WORDS = set().union(*_LIMB_WORDS.values())
_HEAD_WORDS = {"head", "skull"}
_PREFIX_RE = re.compile(r"^(cc_base_|bip0*1[ _]?|b_|def[-_]|mixamorig\d*[_]?|joint_|j_|bn_|rl_)")
ESSENTIAL = ("L_Hip", "R_Hip", "L_Knee", "R_Knee", "L_Ankle", "R_Ankle", "Head",
             "L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist")
_HINTS = {"Hip": "thigh/upleg", "Knee": "knee/shin/calf/leg", "Ankle": "foot/ankle",
          "Shoulder": "upper arm", "Elbow": "forearm", "Wrist": "hand/wrist", "Head": "head"}


def split_name(name: str) -> tuple[str | None, str]:
    """(side "L"/"R"/None, core word) of a bone name, e.g. "mixamorig:LeftUpLeg" -> ("L", "upleg")."""
    n = re.split(r"[:|]", name)[-1].lower().strip()
    for _ in range(2):
        n = _PREFIX_RE.sub("", n)
    toks = [t for t in re.split(r"[^a-z0-9]+", n) if t]
    side = None
    for k, t in enumerate(toks):
        if t in ("l", "left", "r", "right"):
            side = "L" if t[0] == "l" else "R"
            del toks[k]
            # "thigh.L.001": a number after the side marker numbers segments, not bones
            if k == len(toks) - 1 and toks[k].isdigit():
                del toks[k]
            break
    if side is None and toks:
        for word, s in (("left", "L"), ("right", "R")):
            if toks[0].startswith(word) and len(toks[0]) > len(word):
                side, toks[0] = s, toks[0][len(word):]
                break
            if toks[-1].endswith(word) and len(toks[-1]) > len(word):
                side, toks[-1] = s, toks[-1][:-len(word)]
                break
    core = "".join(toks)
    if side is None and len(core) > 1 and core[0] in "lr" and core[1:] in _ALL_LIMB_WORDS:
        side, core = core[0].upper(), core[1:]  # Daz "lThigh", CMU "lfemur"
    return side, core


def _depth(parents, j):
    d = 0
    while parents[j] >= 0:
        j, d = parents[j], d + 1
    return d


def _ancestors(parents, j):
    out = []
    while j >= 0:
        out.append(j)
        j = parents[j]
    return out  # j itself first, root last


def _is_below(parents, child, ancestor):
    return ancestor in _ancestors(parents, child)[1:]


def _lca(parents, joints):
    common = None
    for j in joints:
        a = _ancestors(parents, j)
        common = a if common is None else [x for x in common if x in set(a)]
    return common[0] if common else -1


def detect_mapping(names, parents=None, offsets=None, source: str = "") -> dict[str, int]:
    """SMPL joint name -> bone index. With `parents`, the full map of `map_bones`;
    without, only what the names alone tell (limbs and head), never raising."""
    if parents is not None:
        return map_bones(names, parents, source, offsets)
    return {k: v[0] for k, v in _match_names(names).items()}


def _match_names(names) -> dict[str, list[int]]:
    """Limb roles ("L_Hip", ...) and "Head" -> the bones whose names say so."""
    split = [split_name(n) for n in names]
    cores = {c for _, c in split}
    found: dict[str, list[int]] = {}
    for j, (side, core) in enumerate(split):
        if "twist" in core or "share" in core or core.endswith("end"):
            continue  # helper bones
        if side is None:
            if core in _HEAD_WORDS:
                found.setdefault("Head", []).append(j)
            continue
        for role, words in _LIMB_WORDS.items():
            if core not in words:
                continue
            # Words that mean different bones in different naming schemes.
            if core == "foot" and role == ("Ankle" if "ankle" in cores else "Foot"):
                continue
            if core == "shoulder" and role == ("Collar" if cores & {"collar", "clavicle"} else "Shoulder"):
                continue
            if core == "hand" and role == ("Wrist" if "wrist" in cores else "Hand"):
                continue
            found.setdefault(f"{side}_{role}", []).append(j)
    return found


def map_bones(names, parents, source: str = "", offsets=None) -> dict[str, int]:
    """SMPL joint name -> source joint index, for the SMPL joints the skeleton has.

    Limbs and the head are found by name, the pelvis and chest by where the legs and
    arms branch, Spine1/Spine2/Neck on the paths between them. `offsets` (J, 3), when
    given, picks the spine bones by height on long spines. Raises UDEError listing
    the essential bones it could not find.
    """
    where = f"{source}: " if source else ""
    found = _match_names(names)
    # The bone nearest the root wins (e.g. "thigh.L" over "thigh.L.001").
    out = {k: min(v, key=lambda j: (_depth(parents, j), j)) for k, v in found.items()}
    if "Head" not in out and "L_Shoulder" in out and "R_Shoulder" in out:
        # No bone named head (Rigify's DEF-spine.006): the deepest bone above the chest
        # that is not part of an arm.
        chest = _lca(parents, [out["L_Shoulder"], out["R_Shoulder"]])
        arms = {out[k] for k in ("L_Shoulder", "R_Shoulder", "L_Collar", "R_Collar") if k in out}
        above = [j for j in range(len(parents)) if _is_below(parents, j, chest)
                 and not any(a in _ancestors(parents, j) for a in arms)]
        if above:
            out["Head"] = max(above, key=lambda j: (_depth(parents, j), -j))
    missing = [n for n in ESSENTIAL if n not in out]
    if missing:
        hint = ", ".join(f"{n} ({_HINTS[n.split('_')[-1]]})" for n in missing)
        raise UDEError(f"{where}not a humanoid skeleton that can be retargeted: no bone found for {hint}")
    chains = [("Hip", "Knee", "Ankle", "Foot"), ("Collar", "Shoulder", "Elbow", "Wrist", "Hand")]
    for side in "LR":
        for chain in chains:
            present = [f"{side}_{r}" for r in chain if f"{side}_{r}" in out]
            for a, b in zip(present, present[1:]):
                if not _is_below(parents, out[b], out[a]):
                    raise UDEError(f"{where}bone '{names[out[b]]}' ({b}) is not below '{names[out[a]]}' ({a})")
    pelvis = _lca(parents, [out["L_Hip"], out["R_Hip"], out["Head"]])
    chest = _lca(parents, [out["L_Shoulder"], out["R_Shoulder"]])
    if pelvis < 0 or chest == pelvis or not _is_below(parents, chest, pelvis) \
            or not _is_below(parents, out["Head"], chest):
        raise UDEError(f"{where}not a humanoid skeleton that can be retargeted: no spine between the "
                       f"hips and the arms (the arms must branch off a spine bone below the head)")
    out["Pelvis"], out["Spine3"] = pelvis, chest
    spine = list(reversed(_ancestors(parents, chest)[1:_ancestors(parents, chest).index(pelvis)]))
    if len(spine) > 2:  # keep the two whose heights along the spine best match SMPL's
        steps = [1.0] * (len(spine) + 1)
        if offsets is not None:
            steps = [float(np.linalg.norm(offsets[j])) + 1e-9 for j in spine + [chest]]
        frac = np.cumsum(steps)[:-1] / np.sum(steps)
        picks = sorted({int(np.argmin(np.abs(frac - f))) for f in (0.4, 0.83)})
        spine = [spine[k] for k in picks]
    for name, j in zip(("Spine1", "Spine2"), spine):
        out[name] = j
    neck = list(reversed(_ancestors(parents, out["Head"])[1:_ancestors(parents, out["Head"]).index(chest)]))
    if offsets is not None:  # a joint sitting on the chest (CMU's lowerneck) is not the neck
        rest = np.zeros((len(parents), 3))
        for j, p in enumerate(parents):
            rest[j] = offsets[j] + (rest[p] if p >= 0 else 0.0)
        size = np.ptp(rest, axis=0).max()
        neck = [k for k in neck if np.linalg.norm(rest[k] - rest[chest]) > 0.01 * size]
    if neck:
        out["Neck"] = neck[0]
    for side in "LR":
        if f"{side}_Collar" in out and not _is_below(parents, out[f"{side}_Collar"], chest):
            del out[f"{side}_Collar"]  # a "shoulder" that is not on this arm's chain
    return out


# --- geometry helpers ---------------------------------------------------------------------

def _unit(v, eps=1e-12):
    return v / (np.linalg.norm(v, axis=-1, keepdims=True) + eps)


def _frame(primary, secondary):
    """Orthonormal frame (columns: primary, secondary made orthogonal, their cross)."""
    x = _unit(primary)
    y = _unit(secondary - (secondary @ x) * x)
    return np.stack([x, y, np.cross(x, y)], -1)


def _swing(a, b):
    """Batched smallest rotations taking unit vectors a onto unit vectors b (..., 3, 3)."""
    v = np.cross(a, b)
    c = (a * b).sum(-1)
    k = 1.0 / np.maximum(1.0 + c, 1e-6)
    vx = np.zeros(v.shape[:-1] + (3, 3))
    vx[..., 0, 1], vx[..., 0, 2], vx[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    vx[..., 1, 0], vx[..., 2, 0], vx[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return np.eye(3) + vx + (vx @ vx) * k[..., None, None]


def _cos(a, b):
    return (_unit(a) * _unit(b)).sum(-1)


# Metres per file unit that real files use; CMU's ASF unit is 1/0.45 inch.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.0254 / 0.45}
_SMPL_BODY = None  # measured lazily from the SMPL skeleton


def _body_length(p, m, path):
    """Leg length plus pelvis-to-head spine length: a pose-independent body size."""
    legs = [np.linalg.norm(p[m[f"{s}_Knee"]] - p[m[f"{s}_Hip"]], axis=-1)
            + np.linalg.norm(p[m[f"{s}_Ankle"]] - p[m[f"{s}_Knee"]], axis=-1) for s in "LR"]
    spine = sum(np.linalg.norm(p[a] - p[b], axis=-1) for a, b in zip(path, path[1:]))
    return 0.5 * (legs[0] + legs[1]) + spine


def _upright_score(p, m):
    """How much a pose looks like a standing T/A-pose: up to 5, per frame."""
    spine = p[m["Head"]] - p[m["Pelvis"]]
    s = 0.0
    for side in "LR":
        hip, knee, ankle = p[m[f"{side}_Hip"]], p[m[f"{side}_Knee"]], p[m[f"{side}_Ankle"]]
        sh, el, wr = p[m[f"{side}_Shoulder"]], p[m[f"{side}_Elbow"]], p[m[f"{side}_Wrist"]]
        s = s - _cos(spine, ankle - hip) + _cos(knee - hip, ankle - knee) + 0.5 * _cos(el - sh, wr - el)
    return s - np.abs(_cos(p[m["L_Hip"]] - p[m["R_Hip"]], spine))


def _axis_snap(v):
    """The signed world axis nearest to v."""
    k = int(np.argmax(np.abs(v)))
    out = np.zeros(3)
    out[k] = np.sign(v[k]) or 1.0
    return out


def _rotation_to_y(up):
    """A rotation (signed permutation) taking the axis `up` onto +Y."""
    y = np.array([0.0, 1.0, 0.0])
    if up @ y > 0.5:
        return np.eye(3)
    if up @ y < -0.5:
        return np.diag([1.0, -1.0, -1.0])
    return _swing(up, y)


# --- the retargeting plan -----------------------------------------------------------------

@dataclass
class RetargetPlan:
    """What `bvh_to_motion` decided about a skeleton; useful for checks and messages."""

    mapping: dict[str, int]  # SMPL joint name -> source joint index
    unit: float  # metres per file unit
    unit_name: str
    axes: np.ndarray  # (3, 3) file world -> SMPL world (Y up); det -1 for a mirrored file
    ref_frame: int | None  # None: the file's rest pose is the reference
    names: dict[str, str] = field(default_factory=dict)  # SMPL joint -> source bone name


def plan_retarget(bvh: BVH, scale: float | None = None, ref_frame: int | None = None,
                  _cache: dict | None = None) -> RetargetPlan:
    """Bone map, units, axes and reference pose for `bvh` (see the module docstring)."""
    if bvh.num_frames == 0:
        raise UDEError(f"{bvh.source or 'BVH'}: has no frames to retarget")
    m = map_bones(bvh.names, bvh.parents, bvh.source, bvh.offsets)
    pts = _points(bvh, m)
    pos = pts["pos"]  # (T, K, 3) file world
    key = pts["key"]
    mp = {n: key[("j", j)] for n, j in m.items()}
    rest = pts["rest"]
    path = [key[("j", j)] for j in reversed(_ancestors(bvh.parents, m["Head"])
                                            [:_ancestors(bvh.parents, m["Head"]).index(m["Pelvis"]) + 1])]
    if ref_frame is None:
        if _upright_score(rest, mp) < 3.5:
            score = _upright_score(pos.transpose(1, 0, 2), mp)
            ref_frame = int(np.argmax(score >= score.max() - 0.02))  # the first of the best
    elif not 0 <= ref_frame < bvh.num_frames:
        raise UDEError(f"{bvh.source or 'BVH'}: reference frame {ref_frame} is not in 0..{bvh.num_frames - 1}")
    ref = rest if ref_frame is None else pos[ref_frame]
    # Up: the clip's mean head-above-pelvis direction; the reference pose if that is unclear.
    spine_dirs = _unit(pos[:, mp["Head"]] - pos[:, mp["Pelvis"]]).mean(0)
    if np.linalg.norm(spine_dirs) < 0.3:
        spine_dirs = ref[mp["Head"]] - ref[mp["Pelvis"]]
    axes = _rotation_to_y(_axis_snap(spine_dirs))
    # Handedness: left from the names, forward from the feet; disagreement means a mirror.
    r = ref @ axes.T
    up = _unit(r[mp["Head"]] - r[mp["Pelvis"]])
    left = (r[mp["L_Hip"]] - r[mp["R_Hip"]]) + (r[mp["L_Shoulder"]] - r[mp["R_Shoulder"]])
    fwd = np.cross(left, up)
    toes = 0.0
    for side in "LR":
        tip = pts["tips"].get(f"{side}_Ankle")
        if tip is not None:
            v = r[tip] - r[mp[f"{side}_Ankle"]]
            toes += (v - (v @ up) * up) @ _unit(fwd) / (np.linalg.norm(v) + 1e-12)
    if toes < -0.5:
        axes = np.diag([-1.0, 1.0, 1.0]) @ axes
    if scale is None:
        size = _body_length(ref, mp, path)
        global _SMPL_BODY
        if _SMPL_BODY is None:
            sk = Skeleton().rest_positions()
            _SMPL_BODY = _body_length(sk, J, [0, 3, 6, 9, 12, 15])
        unit_name = min(UNITS, key=lambda u: abs(np.log(max(size * UNITS[u], 1e-9) / (_SMPL_BODY * 1.05))))
        scale = UNITS[unit_name]
    else:
        unit_name = "given"
        if not (np.isfinite(scale) and scale > 0):
            raise UDEError(f"scale must be a positive number of metres per file unit, got {scale}")
    if _cache is not None:
        _cache.update(pts)
    return RetargetPlan(m, float(scale), unit_name, axes, ref_frame,
                        {n: bvh.names[j] for n, j in m.items()})


def _points(bvh: BVH, m: dict[str, int]) -> dict:
    """Positions and rotations of every source point the retarget needs, all frames.

    Points are joints ("j", index) and End Sites ("e", index); "tips" names, for the
    wrists and ankles, the point that gives the hand's / foot's direction.
    """
    parents = bvh.parents
    rest_j = bvh.rest_positions()
    end_rest = [rest_j[j] + off for j, off in bvh.end_sites]
    ends_of = {}
    for e, (j, _) in enumerate(bvh.end_sites):
        ends_of.setdefault(j, []).append(e)
    kids = {j: [] for j in range(bvh.num_joints)}
    for j, p in enumerate(parents):
        if p >= 0:
            kids[p].append(j)
    size = max(np.ptp(rest_j, axis=0).max(), 1e-9)
    eps = 0.01 * size

    def rest_of(pt):
        return rest_j[pt[1]] if pt[0] == "j" else end_rest[pt[1]]

    def tip(j, incoming):
        """The nearest descendants that are not on top of j; of those, the most in line."""
        level = [("j", k) for k in kids[j]] + [("e", e) for e in ends_of.get(j, [])]
        while level:
            far = [pt for pt in level if np.linalg.norm(rest_of(pt) - rest_j[j]) > eps]
            if far:
                return max(far, key=lambda pt: _cos(rest_of(pt) - rest_j[j], incoming))
            nxt = []
            for pt in level:
                if pt[0] == "j":
                    nxt += [("j", k) for k in kids[pt[1]]] + [("e", e) for e in ends_of.get(pt[1], [])]
            level = nxt
        return None

    tips = {}
    for side in "LR":
        w, el = m[f"{side}_Wrist"], m[f"{side}_Elbow"]
        tips[f"{side}_Wrist"] = tip(w, rest_j[w] - rest_j[el])
        a, k = m[f"{side}_Ankle"], m[f"{side}_Knee"]
        toe = m.get(f"{side}_Foot")
        tips[f"{side}_Ankle"] = ("j", toe) if toe is not None else tip(a, rest_j[a] - rest_j[k])
    points = [("j", j) for j in sorted(set(m.values()))]
    # Joints between the pelvis and the head, for the spine length; drivers are parents.
    head_path = _ancestors(parents, m["Head"])
    points += [("j", j) for j in head_path[:head_path.index(m["Pelvis"]) + 1]]
    points += [("j", parents[j]) for j in m.values() if parents[j] >= 0]
    points += [t for t in tips.values() if t is not None]
    points += [("j", parents[t[1]]) if t[0] == "j" else ("j", bvh.end_sites[t[1]][0])
               for t in tips.values() if t is not None]
    points = list(dict.fromkeys(points))
    joints = sorted({pt[1] for pt in points if pt[0] == "j"} | {bvh.end_sites[pt[1]][0] for pt in points
                                                                 if pt[0] == "e"})
    jpos, jrot = bvh.fk(joints=joints)
    slot = {j: i for i, j in enumerate(joints)}
    t = bvh.num_frames
    pos = np.zeros((t, len(points), 3))
    rots = np.zeros((t, len(points), 3, 3))
    rest = np.zeros((len(points), 3))
    for i, pt in enumerate(points):
        if pt[0] == "j":
            pos[:, i], rots[:, i] = jpos[:, slot[pt[1]]], jrot[:, slot[pt[1]]]
        else:
            owner, off = bvh.end_sites[pt[1]]
            r = jrot[:, slot[owner]]
            pos[:, i] = jpos[:, slot[owner]] + r @ off
            rots[:, i] = r
        rest[i] = rest_of(pt)
    key = {pt: i for i, pt in enumerate(points)}
    return {"pos": pos, "rot": rots, "rest": rest, "key": key,
            "tips": {k: (key[v] if v is not None else None) for k, v in tips.items()},
            "tip_points": tips}


# --- BVH -> Motion ------------------------------------------------------------------------

_SPINE_CHAIN = ("Spine1", "Spine2", "Spine3", "Neck", "Head")
_CHUNK = 8192  # frames converted at a time


def _body_frame(pelvis, head, hip_l, hip_r, sh_l, sh_r):
    """Columns: the body's left, up and forward directions in a pose."""
    up = _unit(head - pelvis)
    across = (hip_l - hip_r) + (sh_l - sh_r)
    left = _unit(across - (across @ up) * up)
    return np.stack([left, up, np.cross(left, up)], -1)


def _frame_pair(p_src, p_smpl, secs_src, secs_smpl):
    """Source and SMPL frames from matching (primary, secondary) choices.

    The first secondary that is not parallel to the primary on both sides is used,
    so both frames are always built from the same anatomical directions.
    """
    for s_src, s_smpl in zip(secs_src, secs_smpl):
        if abs(_cos(p_src, s_src)) < 0.95 and abs(_cos(p_smpl, s_smpl)) < 0.95:
            return _frame(p_src, s_src), _frame(p_smpl, s_smpl)
    return _frame(p_src, secs_src[-1]), _frame(p_smpl, secs_smpl[-1])


def bvh_to_motion(bvh: BVH, *, fps: float | None = None, scale: float | None = None,
                  ref_frame: int | None = None) -> Motion:
    """Retarget a humanoid BVH onto SMPL-24 (metres, Y up; trans = the pelvis joint).

    fps overrides the file's Frame Time (some CMU conversions state the wrong rate);
    scale (metres per file unit) overrides unit detection; ref_frame forces the frame
    used as the reference pose instead of the rest pose.
    """
    cache: dict = {}
    plan = plan_retarget(bvh, scale, ref_frame, cache)
    m, axes, unit = plan.mapping, plan.axes, plan.unit
    key, tips = cache["key"], cache["tips"]

    def to_smpl_world(frames):  # positions in metres, rotations; proper even for a mirror
        return (np.einsum("ij,tkj->tki", axes, cache["pos"][frames]) * unit,
                axes @ cache["rot"][frames] @ axes.T)

    if plan.ref_frame is None:
        ref_p = cache["rest"] @ axes.T * unit
        ref_r = np.broadcast_to(np.eye(3), cache["rot"].shape[1:])
    else:
        ref_p, ref_r = (a[0] for a in to_smpl_world(slice(plan.ref_frame, plan.ref_frame + 1)))
    parents = bvh.parents
    sk = Skeleton().rest_positions()

    def P(j):  # source joint index -> point slot
        return key[("j", j)]

    def at(n):  # reference-pose position of the source bone mapped to SMPL joint n
        return ref_p[P(m[n])]

    def vec(a, b):  # reference-pose vector between point slots
        return ref_p[b] - ref_p[a]

    body = _body_frame(at("Pelvis"), at("Head"), at("L_Hip"), at("R_Hip"), at("L_Shoulder"), at("R_Shoulder"))
    body_smpl = _body_frame(*(sk[J[n]] for n in ("Pelvis", "Head", "L_Hip", "R_Hip", "L_Shoulder", "R_Shoulder")))
    eps = 0.01 * np.ptp(ref_p, axis=0).max()

    # Per SMPL joint: (driver slot, C, align (target slot, origin slot) or None);
    # None means "no source bone: keep the parent's world rotation".
    specs: list = [None] * NUM_JOINTS
    frames_src: dict[int, np.ndarray] = {}
    frames_smpl: dict[int, np.ndarray] = {}

    def set_spec(j, driver, f_src, f_smpl, align=None):
        frames_src[j], frames_smpl[j] = f_src, f_smpl
        specs[j] = (driver, f_src @ f_smpl.T, align)

    def set_dir(j, driver, d_src, d_smpl, secs, align=None):
        """secs: pairs (source direction, SMPL direction), in order of preference."""
        f_src, f_smpl = _frame_pair(d_src, d_smpl, [a for a, _ in secs], [b for _, b in secs])
        set_spec(j, driver, f_src, f_smpl, align)

    def inherit(j, driver):
        p = PARENTS[j]
        while p not in frames_src:  # an SMPL joint the source lacks: use its parent
            p = PARENTS[p]
        set_spec(j, driver, frames_src[p], frames_smpl[p])

    def body_dir(k):  # body axis k (0 left, 1 up, 2 forward) in the source and in SMPL
        return body[:, k], body_smpl[:, k]

    def across(a, b):
        return at(a) - at(b), sk[J[a]] - sk[J[b]]

    # Pelvis: the across-hips line, turned about it so that it is level in an upright
    # reference pose (the spine may bend there; gravity does not), else along the body.
    pel = m["Pelvis"]
    hips_src, hips_smpl = across("L_Hip", "R_Hip")
    up = np.array([0.0, 1.0, 0.0])
    level = (up, up) if body[:, 1] @ up > 0.8 else body_dir(1)
    set_dir(J["Pelvis"], P(pel), hips_src, hips_smpl, [level, body_dir(2)], (P(m["L_Hip"]), P(m["R_Hip"])))
    # Spine, neck, head.
    src_of = dict(m)
    chain = [n for n in _SPINE_CHAIN if n in m]
    if "Spine1" not in m:
        src_of["Spine1"] = pel  # no spine bone below the chest: Spine1 starts at the pelvis
        chain = ["Spine1"] + chain
    head_path = list(reversed(_ancestors(parents, m["Head"])))
    sh_src, sh_smpl = across("L_Shoulder", "R_Shoulder")
    secs = {"Spine1": [(hips_src, hips_smpl)], "Spine2": [(hips_src + sh_src, hips_smpl + sh_smpl)],
            "Spine3": [(sh_src, sh_smpl)], "Neck": [(sh_src, sh_smpl)]}
    for i, name in enumerate(chain):
        j, s = J[name], src_of[name]
        if name == "Head":
            inherit(j, P(s))
            continue
        nxt = chain[i + 1]
        t_src = src_of[nxt]
        smpl_dir = sk[J[nxt]] - sk[J["Pelvis"] if s == pel else j]
        sec = secs[name] + [body_dir(0), body_dir(2)]
        if np.linalg.norm(vec(P(s), P(t_src))) > eps:
            set_dir(j, P(parents[t_src]), vec(P(s), P(t_src)), smpl_dir, sec, (P(t_src), P(s)))
            continue
        # The next bone has no length here (CMU's lowerneck sits on the thorax): take the
        # direction to the next joint further up, and this joint's own rotation.
        further = [k for k in head_path[head_path.index(t_src) + 1:] if np.linalg.norm(vec(P(s), P(k))) > eps]
        if further:
            set_dir(j, P(s), vec(P(s), P(further[0])), smpl_dir, sec)
        else:
            inherit(j, P(s))
    # Limbs. The secondary direction is the elbow / knee hinge axis: measured when the
    # limb is bent in the reference pose, else from the body (in SMPL's rest pose arms
    # bend forwards and knees backwards).
    for side in "LR":
        for upper, lower, end, bend in (("Shoulder", "Elbow", "Wrist", 1.0), ("Hip", "Knee", "Ankle", -1.0)):
            a, b, c = (m[f"{side}_{n}"] for n in (upper, lower, end))
            ja, jb, jc = (J[f"{side}_{n}"] for n in (upper, lower, end))
            u, lo = vec(P(a), P(b)), vec(P(b), P(c))
            su, slo = sk[jb] - sk[ja], sk[jc] - sk[jb]
            n_smpl = np.cross(su, body_smpl[:, 2] * bend)
            bent = _cos(u, lo) < np.cos(np.deg2rad(25))
            n_src = np.cross(u, lo) if bent else np.cross(u, body[:, 2] * bend)
            sec = [(n_src, n_smpl), body_dir(1), body_dir(0)]
            set_dir(ja, P(parents[b]), u, su, sec, (P(b), P(a)))
            set_dir(jb, P(parents[c]), lo, slo, sec, (P(c), P(b)))
            # Wrist / ankle: towards the hand / toes, same hinge axis.
            tip = tips.get(f"{side}_{end}")
            child = J[f"{side}_Hand"] if end == "Wrist" else J[f"{side}_Foot"]
            if tip is not None and np.linalg.norm(vec(P(c), tip)) > eps:
                pt = cache["tip_points"][f"{side}_{end}"]
                owner = parents[pt[1]] if pt[0] == "j" else bvh.end_sites[pt[1]][0]
                drv = P(owner) if owner == c or _is_below(parents, owner, c) else P(c)
                set_dir(jc, drv, vec(P(c), tip), sk[child] - sk[jc], sec, (tip, P(c)))
            else:
                inherit(jc, P(c))
        if f"{side}_Collar" in m:
            col, sh = m[f"{side}_Collar"], m[f"{side}_Shoulder"]
            jcol = J[f"{side}_Collar"]
            if np.linalg.norm(vec(P(col), P(sh))) > eps:
                set_dir(jcol, P(parents[sh]), vec(P(col), P(sh)), sk[J[f"{side}_Shoulder"]] - sk[jcol],
                        [body_dir(1), body_dir(2)], (P(sh), P(col)))
        for leaf in ("Foot", "Hand"):  # toes, hand: leaves in SMPL, turned by their own bone
            if f"{side}_{leaf}" in m:
                inherit(J[f"{side}_{leaf}"], P(m[f"{side}_{leaf}"]))

    # World rotations, parents first (SMPL's joint order lists parents first), in chunks
    # of frames so that long clips do not need gigabytes.
    trans, poses = [], []
    for start in range(0, bvh.num_frames, _CHUNK):
        pos, grot = to_smpl_world(slice(start, start + _CHUNK))
        world = np.zeros((len(pos), NUM_JOINTS, 3, 3))
        for j in range(NUM_JOINTS):
            if specs[j] is None:
                world[:, j] = world[:, PARENTS[j]]
                continue
            d, c, align = specs[j]
            w = grot[:, d] @ ref_r[d].T @ c
            if align is not None:  # swing the SMPL bone onto the source bone's direction
                target, origin = align
                want = _unit(pos[:, target] - pos[:, origin])
                w = _swing(_unit(w @ frames_smpl[j][:, 0]), want) @ w
            world[:, j] = w
        local = world.copy()
        for j in range(1, NUM_JOINTS):
            local[:, j] = np.swapaxes(world[:, PARENTS[j]], -1, -2) @ world[:, j]
        poses.append(rot.matrix_to_axis_angle(local))
        trans.append(pos[:, P(pel)])
    return Motion(fps if fps is not None else _nice_fps(bvh.frame_time), np.concatenate(trans),
                  np.concatenate(poses))


def _nice_fps(frame_time: float) -> float:
    fps = 1.0 / frame_time
    return float(round(fps)) if abs(fps - round(fps)) < 1e-3 * fps else fps


# --- Motion -> BVH ------------------------------------------------------------------------

def motion_to_bvh(motion: Motion, *, skeleton: Skeleton | None = None, unit: str | float = "m",
                  order: str = "ZXY") -> BVH:
    """The SMPL skeleton as a BVH: root position + rotations, 3 rotation channels elsewhere.

    unit: "m", "cm" or a number of file units per metre; order: Euler channel order.
    """
    skeleton = skeleton or Skeleton()
    if isinstance(unit, str):
        if unit not in ("m", "cm", "mm"):
            raise UDEError(f"BVH unit must be 'm', 'cm' or 'mm', got '{unit}'")
        k = {"m": 1.0, "cm": 100.0, "mm": 1000.0}[unit]
    else:
        k = float(unit)
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise UDEError(f"rotation order must be a permutation of XYZ, got '{order}'")
    parents = skeleton.parents
    dfs = dfs_order(parents)
    new = {j: i for i, j in enumerate(dfs)}
    rotch = tuple(f"{a}rotation" for a in order)
    channels = [(("Xposition", "Yposition", "Zposition") if parents[j] < 0 else ()) + rotch for j in dfs]
    local = rot.axis_angle_to_matrix(motion.poses.astype(np.float64))
    euler = rot.matrix_to_euler(local, order)  # (T, 24, 3) degrees
    if len(euler) > 1:
        euler = np.unwrap(euler, period=360.0, axis=0)  # no 360-degree jumps between frames
    cols = []
    for j in dfs:
        if parents[j] < 0:
            cols.append(motion.trans.astype(np.float64) * k)
        cols.append(euler[:, j])
    data = np.concatenate(cols, 1) if cols else np.zeros((motion.num_frames, 0))
    rest = skeleton.rest_positions()
    ends = []
    for j in dfs:
        if j in parents:
            continue
        # Leaf bones get a short tip so viewers draw them: along the bone, or up for the head.
        p = parents[j]
        d = rest[j] - rest[p] if p >= 0 else np.array([0.0, 0.1, 0.0])
        tip = np.array([0.0, 0.1, 0.0]) if skeleton.names[j] == "Head" else 0.5 * d
        if skeleton.names[j] in ("L_Foot", "R_Foot"):
            tip = np.array([0.0, 0.0, 0.05])
        ends.append((new[j], tip * k))
    return BVH([skeleton.names[j] for j in dfs], [new[parents[j]] if parents[j] >= 0 else -1 for j in dfs],
               skeleton.offsets[dfs] * k, channels, 1.0 / motion.fps, data, ends)


# --- files --------------------------------------------------------------------------------

def load_bvh_motion(path: str | Path, *, fps: float | None = None, scale: float | None = None) -> Motion:
    """Read a humanoid BVH file as an SMPL Motion."""
    return bvh_to_motion(read_bvh(path), fps=fps, scale=scale)


def save_bvh_motion(motion: Motion, path: str | Path, *, unit: str | float = "m", order: str = "ZXY") -> None:
    """Write a Motion as a BVH file of the SMPL skeleton (Blender imports it as is)."""
    write_bvh(path, motion_to_bvh(motion, unit=unit, order=order))
