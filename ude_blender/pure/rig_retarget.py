"""Retarget SMPL-24 motion onto any armature: pure numpy, no bpy, so it is unit-testable.

The rig is described by its rest pose in armature space (Blender's `bone.matrix_local`,
the parent of each bone, each bone's rotation mode). The recipe:

1. The rig's own frame F (SMPL axes -> armature axes) comes from its rest pose: left from
   the hips and shoulders, up from the pelvis to the neck. For a Blender-standard rig facing
   -Y with Z up, F is the Y-up -> Z-up turn; a Mixamo FBX import (Y up inside the armature)
   gets the identity. A joint's world rotation G (SMPL's frames are world-aligned at rest)
   becomes W = F G F^T in armature axes.
2. Rest-pose alignment: for every mapped bone, the rotation A that turns the rig's rest
   direction of that limb (its joint to the next mapped joint down the chain) onto SMPL's
   T-pose direction. A-pose arms, splayed legs, a straight spine all land on SMPL's rest.
3. The posed armature-space rotation of the bone is then P = W A B, B its rest rotation;
   Blender's local (basis) rotation is P relative to where its parent's pose carries its
   rest: basis = (P_parent B_parent^-1 B)^-1 P, which reduces to B^-1 R B for a rig whose
   bones match SMPL's. Any bone roll and any extra bones in between are handled, because
   only armature-space directions are compared.
4. Root motion is SMPL's pelvis displacement from its rest height, in F, scaled by the
   ratio of leg lengths so the feet do not slide; optionally in place.
5. Planted feet (`plant_on_rig`): the rig's own proportions differ from SMPL's, so scaled
   root motion alone still lets its feet slide a little. Steps 1-3 make every mapped limb
   point where SMPL's does, so the rig's joints are the forward kinematics of SMPL's
   rotations over SMPL's tree with the rig's limb lengths (`rig_skeleton`); the engine's
   foot locking and leg IK run on that skeleton before solving, with the motion's contacts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .engine import UDEError
from .engine import rotations as rot
from .engine import skeleton as sk

# SMPL (Y up, +X left, +Z forward) -> Blender (Z up, the figure faces -Y, its left is +X).
Y_UP_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])

JOINTS = sk.JOINT_NAMES
JOINT_INDEX = {n: i for i, n in enumerate(JOINTS)}
# Which child continues a joint's limb where it has several: the spine, not a hip or a collar.
_MAIN_CHILD = {0: 3, 9: 12}
# Leaf joints have no child; their limb points this way in SMPL's T-pose (SMPL axes).
_LEAF_DIRECTION = {15: (0, 1, 0), 10: (0, 0, 1), 11: (0, 0, 1), 22: (1, 0, 0), 23: (-1, 0, 0)}
_LEFT_RIGHT_PAIRS = ((1, 2), (16, 17), (13, 14), (4, 5), (18, 19))
_UP_JOINTS = (12, 9, 15, 6, 3)

EULER_MODES = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def main_child(j: int) -> int | None:
    if j in _MAIN_CHILD:
        return _MAIN_CHILD[j]
    children = [c for c, p in enumerate(sk.PARENTS) if p == j]
    return children[0] if children else None


@dataclass(frozen=True)
class Rig:
    """An armature's rest pose: what the retargeter needs to know of it."""

    names: tuple[str, ...]
    parents: tuple[int, ...]  # index of each bone's parent, -1 for a root
    rest: np.ndarray  # (B, 4, 4) armature-space rest matrices (bone.matrix_local)
    tails: np.ndarray  # (B, 3) armature-space tails
    rotation_modes: tuple[str, ...] = ()  # pose bones' rotation_mode; default QUATERNION
    connected: tuple[bool, ...] = ()  # bone.use_connect: such a bone cannot be moved

    def __post_init__(self):
        object.__setattr__(self, "rest", np.asarray(self.rest, dtype=np.float64).reshape(-1, 4, 4))
        object.__setattr__(self, "tails", np.asarray(self.tails, dtype=np.float64).reshape(-1, 3))
        n = len(self.names)
        if not self.rotation_modes:
            object.__setattr__(self, "rotation_modes", ("QUATERNION",) * n)
        if not self.connected:
            object.__setattr__(self, "connected", (False,) * n)
        if not (len(self.parents) == len(self.rest) == len(self.tails) == n
                and len(self.rotation_modes) == len(self.connected) == n):
            raise ValueError("rig arrays disagree in length")

    @property
    def heads(self) -> np.ndarray:
        return self.rest[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        # Rest matrices of a scaled armature still carry no bone scale, but normalising
        # keeps the maths exact if a file stores slightly denormal ones.
        r = self.rest[:, :3, :3]
        return r / np.linalg.norm(r, axis=1, keepdims=True)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise UDEError(f"the armature has no bone named {name!r}") from None

    def ancestors(self, b: int) -> list[int]:
        out, p = [], self.parents[b]
        while p >= 0:
            out.append(p)
            p = self.parents[p]
        return out


@dataclass
class Plan:
    """Everything about a rig that does not depend on the motion."""

    rig: Rig
    bones: dict[int, int]  # SMPL joint -> bone
    frame: np.ndarray  # (3, 3) SMPL axes -> armature axes
    align: dict[int, np.ndarray]  # SMPL joint -> (3, 3) rest alignment, armature axes
    scale: float  # armature units per SMPL metre
    root: int | None  # bone that carries root motion
    order: list[int]  # bones to solve, parents first
    hold: list[int]  # unmapped ancestors of mapped bones: keyed at rest
    parents: tuple[int, ...] = ()  # whose pose each bone inherits (the hierarchy, or measured)
    skeleton: sk.Skeleton = field(default_factory=sk.Skeleton)
    warnings: list[str] = field(default_factory=list)
    joint_heads: dict = field(default_factory=dict)  # SMPL joint -> rest head of its (geometry) bone


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation turning direction a onto direction b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        # Opposite: half a turn about any axis perpendicular to a.
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return rot.axis_angle_to_matrix(perp / np.linalg.norm(perp) * np.pi)
    return rot.axis_angle_to_matrix(axis / s * np.arctan2(s, c))


def _snap_to_axes(frame: np.ndarray, max_degrees: float = 25.0) -> np.ndarray:
    """Rigs are modelled along the axes; snap a frame measured from joints onto them."""
    snapped = np.zeros((3, 3))
    for col in range(3):
        i = int(np.argmax(np.abs(frame[:, col])))
        snapped[i, col] = np.sign(frame[i, col])
    if abs(np.linalg.det(snapped) - 1) > 1e-6:
        return frame
    cos = (np.trace(snapped.T @ frame) - 1) / 2
    return snapped if np.degrees(np.arccos(np.clip(cos, -1, 1))) <= max_degrees else frame


def rig_frame(heads: dict[int, np.ndarray]) -> np.ndarray:
    """Columns: the rig's left, up and forward in armature axes (SMPL's X, Y, Z)."""
    left = sum((heads[a] - heads[b] for a, b in _LEFT_RIGHT_PAIRS if a in heads and b in heads),
               np.zeros(3))
    top = next((j for j in _UP_JOINTS if j in heads), None)
    if np.linalg.norm(left) < 1e-9 or top is None or 0 not in heads:
        raise UDEError("cannot tell which way the rig faces: map the pelvis, a spine or neck "
                       "bone and both hips or both shoulders")
    up = heads[top] - heads[0]
    if np.linalg.norm(up) < 1e-9:
        raise UDEError("cannot tell which way is up: the pelvis and spine bones start at one point")
    up = up / np.linalg.norm(up)
    left = left - np.dot(left, up) * up
    left = left / np.linalg.norm(left)
    frame = np.stack([left, up, np.cross(left, up)], axis=1)
    return _snap_to_axes(frame)


def _leg_length(heads: dict[int, np.ndarray], rest: np.ndarray) -> float | None:
    legs = [np.linalg.norm(heads[h] - heads[k]) + np.linalg.norm(heads[k] - heads[a])
            for h, k, a in ((1, 4, 7), (2, 5, 8)) if all(j in heads for j in (h, k, a))]
    if legs:
        smpl = np.mean([np.linalg.norm(rest[h] - rest[k]) + np.linalg.norm(rest[k] - rest[a])
                        for h, k, a in ((1, 4, 7), (2, 5, 8))])
        return float(np.mean(legs) / smpl)
    top = next((j for j in _UP_JOINTS if j in heads), None)
    if top is None:
        return None
    return float(np.linalg.norm(heads[top] - heads[0]) / np.linalg.norm(rest[top] - rest[0]))


def plan(rig: Rig, bones: dict[str, str], root: str | None = None,
         geometry: dict[str, str] | None = None, skeleton: sk.Skeleton | None = None,
         follows: dict[str, str | None] | None = None) -> Plan:
    """Prepare retargeting onto `rig`.

    bones: SMPL joint name -> bone name. root: the bone that takes root motion (default
    the pelvis bone). geometry: SMPL joint -> a bone whose rest head marks that joint, for
    rigs whose animated controls sit elsewhere (Rigify's FK controls); default `bones`.
    follows: for rigs whose controls follow each other through constraints rather than
    parenting, the mapped bone whose rotation each mapped bone inherits (None: none),
    as measured on the rig (blender_rig.probe_follows); default the bone hierarchy.
    """
    skeleton = skeleton or sk.Skeleton()
    unknown = sorted(set(bones) - set(JOINT_INDEX))
    if unknown:
        raise UDEError(f"not SMPL joint names: {', '.join(unknown)}")
    mapped = {JOINT_INDEX[j]: rig.index(b) for j, b in bones.items() if b}
    if 0 not in mapped:
        raise UDEError("the bone mapping has no bone for the Pelvis")
    seen: dict[int, int] = {}
    for j, b in sorted(mapped.items()):
        if b in seen:
            raise UDEError(f"bone {rig.names[b]!r} is mapped to both {JOINTS[seen[b]]} and {JOINTS[j]}")
        seen[b] = j
    geo = dict(mapped)
    for j, b in (geometry or {}).items():
        if b and JOINT_INDEX.get(j) in mapped:
            geo[JOINT_INDEX[j]] = rig.index(b)
    heads = {j: rig.heads[b] for j, b in geo.items()}

    frame = rig_frame(heads)
    smpl_rest = skeleton.rest_positions()
    warnings = []
    scale = _leg_length(heads, smpl_rest)
    if scale is None or not np.isfinite(scale) or scale <= 0:
        scale = 1.0
        warnings.append("could not measure the rig's size; root motion is not scaled")

    align = {}
    for j, b in mapped.items():
        # Walk down the limb to the next mapped joint: a rig with fewer spine bones than
        # SMPL still points its bone at the joint it reaches.
        c = main_child(j)
        while c is not None and c not in geo:
            c = main_child(c)
        target = None
        if c is not None:
            target = heads[c] - heads[j]
            source = smpl_rest[c] - smpl_rest[j]
        if target is None or np.linalg.norm(target) < 1e-6:
            g = geo[j]
            target = rig.tails[g] - rig.heads[g]
            nxt = main_child(j)
            source = (smpl_rest[nxt] - smpl_rest[j]) if nxt is not None else np.array(_LEAF_DIRECTION[j], float)
        if np.linalg.norm(target) < 1e-9:
            align[j] = np.eye(3)
            continue
        align[j] = rotation_between(target, frame @ source)

    root_bone = rig.index(root) if root else mapped[0]
    if rig.connected[root_bone]:
        warnings.append(f"bone {rig.names[root_bone]!r} is connected to its parent and cannot move: no root motion")
        root_bone = None

    parents = list(rig.parents)
    for name, parent in (follows or {}).items():
        parents[rig.index(name)] = rig.index(parent) if parent else -1
    needed = set(mapped.values()) | ({root_bone} if root_bone is not None else set())
    for b in list(needed):
        needed.update(rig.ancestors(b))
    depth: dict[int, int] = {}
    for b in needed:
        d, p = 0, parents[b]
        while p >= 0:
            d, p = d + 1, parents[p]
            if d > len(parents):
                raise UDEError(f"bone {rig.names[b]!r} follows itself through other bones")
        depth[b] = d
    order = sorted(needed, key=lambda b: (depth[b], b))
    hold = [b for b in order if b not in mapped.values() and b != root_bone]
    return Plan(rig, mapped, frame, align, scale, root_bone, order, hold, tuple(parents), skeleton, warnings,
                joint_heads=heads)


@dataclass
class Solution:
    basis: dict[int, np.ndarray]  # bone -> (T, 3, 3) local (basis) rotation
    location: np.ndarray | None  # (T, 3) root bone's local location, or None
    posed: dict[int, np.ndarray]  # bone -> (T, 3, 3) armature-space rotation (for tests)


def world_rotations(poses: np.ndarray, skeleton: sk.Skeleton) -> np.ndarray:
    local = rot.axis_angle_to_matrix(np.asarray(poses, dtype=np.float64))
    _, world = sk.forward_kinematics(local, np.zeros(local.shape[:-3] + (3,)), skeleton.offsets)
    return world


def solve(p: Plan, poses: np.ndarray, trans: np.ndarray, in_place: bool = False) -> Solution:
    """Local rotations of every mapped bone, and the root bone's location, per frame."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 24, 3)
    trans = np.asarray(trans, dtype=np.float64).reshape(-1, 3)
    n = len(poses)
    world = world_rotations(poses, p.skeleton)  # (T, 24, 3, 3)
    F = p.frame
    R = p.rig.rotations
    bone_joint = {b: j for j, b in p.bones.items()}
    posed, basis = {}, {}
    for b in p.order:
        parent = p.parents[b]
        if parent >= 0 and parent in posed:
            rest_in_pose = posed[parent] @ (R[parent].T @ R[b])
        else:
            rest_in_pose = np.broadcast_to(R[b], (n, 3, 3))
        j = bone_joint.get(b)
        if j is None:
            posed[b] = rest_in_pose
            continue
        target = F @ world[:, j] @ F.T @ (p.align[j] @ R[b])
        basis[b] = np.swapaxes(rest_in_pose, -1, -2) @ target
        posed[b] = target
    location = None
    if p.root is not None:
        ref = np.array([0.0, sk.pelvis_height(p.skeleton), 0.0])
        delta = (trans - ref) * p.scale
        if in_place:
            delta[:, [0, 2]] = 0.0
        location = delta @ F.T @ R[p.root]  # (R^T F d) per row: armature delta into the bone's rest axes
    return Solution(basis, location, posed)


def rig_skeleton(p: Plan) -> sk.Skeleton:
    """SMPL's joint tree with the rig's proportions, in SMPL axes and SMPL metres (rig units
    divided by the plan's scale); joints the rig does not map keep SMPL's offsets. Its
    pelvis height puts the rig's lowest resting foot joint on y = 0."""
    heads, F = p.joint_heads, p.frame
    off = np.array(p.skeleton.offsets, dtype=np.float64)
    for c in range(1, len(sk.PARENTS)):
        j = sk.PARENTS[c]
        if c in heads and j in heads and j in p.align:
            off[c] = F.T @ p.align[j] @ (heads[c] - heads[j]) / p.scale
    rest = sk.Skeleton(offsets=off).rest_positions()
    off[0] = (0.0, -rest[list(sk.FOOT_JOINTS), 1].min(), 0.0)
    return sk.Skeleton(offsets=off)


def plant_on_rig(p: Plan, poses: np.ndarray, trans: np.ndarray, fps: float,
                 contacts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Poses and pelvis positions (SMPL's, ready for `solve`) whose feet stay planted on
    this rig: the engine's foot locking on `rig_skeleton(p)`. contacts: (T, 4) per frame
    (ude_core.motion.contacts), or None to detect them on the rig."""
    from .engine import module

    cleanup = module("post.cleanup")
    rig_sk = rig_skeleton(p)
    shift = np.array([0.0, sk.pelvis_height(rig_sk) - sk.pelvis_height(p.skeleton), 0.0])
    poses, trans_rig, _ = cleanup.plant_feet(poses, np.asarray(trans, dtype=np.float64) + shift, fps,
                                             rig_sk, contacts)
    return poses, trans_rig - shift


@dataclass
class ObjectChannel:
    """An F-curve of a custom property on the armature object itself (not a bone)."""

    prop: str
    values: np.ndarray
    index: int = 0
    bone: str = "UDE Contacts"  # the F-curve group

    @property
    def data_path(self) -> str:
        return f'["{escape(self.prop)}"]'


CONTACT_PREFIX = "ude_contact_"


def module_contacts():
    """The engine's contacts module (pure numpy)."""
    from .engine import module

    return module("motion.contacts")


def contact_channels(contacts: np.ndarray) -> list[ObjectChannel]:
    """One 0/1 channel per contact column, named ude_contact_left_heel etc."""
    names = module_contacts().CONTACT_NAMES
    c = np.asarray(contacts, dtype=bool)
    return [ObjectChannel(CONTACT_PREFIX + n, c[:, k].astype(np.float32)) for k, n in enumerate(names)]


# --- Blender channels --------------------------------------------------------------------

@dataclass
class Channel:
    """One F-curve: a property index of one pose bone, one value per key (or one held value)."""

    bone: str
    prop: str  # rotation_quaternion, rotation_euler, rotation_axis_angle, location, or '["name"]'
    index: int
    values: np.ndarray

    @property
    def data_path(self) -> str:
        sep = "" if self.prop.startswith("[") else "."
        return f'pose.bones["{escape(self.bone)}"]{sep}{self.prop}'


def escape(name: str) -> str:
    """As bpy.utils.escape_identifier, for a name inside a data path's quotes."""
    return name.replace("\\", "\\\\").replace('"', '\\"')


def continuous_quats(q: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions stay on one hemisphere (no interpolation flips)."""
    q = q.copy()
    flips = np.cumsum(np.r_[0, (np.sum(q[1:] * q[:-1], axis=-1) < 0).astype(int)]) % 2
    q[flips == 1] *= -1
    return q


def matrix_to_blender_euler(m: np.ndarray, mode: str) -> np.ndarray:
    """(T,3,3) -> (T,3) radians in x, y, z order for Blender's euler `mode`, unwrapped in time.

    Blender's 'XYZ' applies X first: R = Rz Ry Rx, i.e. the intrinsic order "ZYX".
    """
    order = mode[::-1]
    angles = np.radians(rot.matrix_to_euler(m, order))  # one column per axis of `order`
    out = np.empty_like(angles)
    for col, axis in enumerate(order):
        out[:, "XYZ".index(axis)] = angles[:, col]
    return np.unwrap(out, axis=0)


def rotation_channels(bone: str, mode: str, mats: np.ndarray) -> list[Channel]:
    if mode in EULER_MODES:
        values, prop = matrix_to_blender_euler(mats, mode), "rotation_euler"
    else:
        q = continuous_quats(rot.matrix_to_quat(mats))
        if mode == "AXIS_ANGLE":
            aa = rot.quat_to_axis_angle(q)
            angle = np.linalg.norm(aa, axis=-1, keepdims=True)
            axis = np.where(angle > 1e-9, aa / np.maximum(angle, 1e-12), [0.0, 1.0, 0.0])
            values, prop = np.concatenate([angle, axis], -1), "rotation_axis_angle"
        else:
            values, prop = q, "rotation_quaternion"
    return [Channel(bone, prop, i, values[:, i]) for i in range(values.shape[1])]


def rest_channels(bone: str, mode: str) -> list[Channel]:
    """Held rest-pose values: an unkeyed ancestor left posed would shift the whole chain."""
    chans = rotation_channels(bone, mode, np.eye(3)[None])
    return chans + [Channel(bone, "location", i, np.zeros(1)) for i in range(3)]


def channels(p: Plan, s: Solution, properties: dict[str, dict[str, float]] | None = None) -> list[Channel]:
    rig = p.rig
    out: list[Channel] = []
    for b in p.order:
        name, mode = rig.names[b], rig.rotation_modes[b]
        if b in s.basis:
            out += rotation_channels(name, mode, s.basis[b])
        elif b in p.hold:
            out += rest_channels(name, mode)
            continue
        elif b == p.root:  # a root that only moves (Rigify's torso)
            out += rotation_channels(name, mode, np.eye(3)[None])
        if b == p.root and s.location is not None:
            out += [Channel(name, "location", i, s.location[:, i]) for i in range(3)]
    for bone, props in (properties or {}).items():
        if bone in rig.names:
            out += [Channel(bone, f'["{escape(k)}"]', 0, np.array([float(v)])) for k, v in props.items()]
    return out


