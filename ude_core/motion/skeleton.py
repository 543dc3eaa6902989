"""The SMPL 24-joint tree, its mean rest skeleton, and forward kinematics.

World frame: metres, Y up, +Z forward, +X to the body's left. In the rest pose
(T-pose) every joint frame is aligned with the world, so a local rotation is a
rotation in world axes at rest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import rotations as rot

JOINT_NAMES = (
    "Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2", "L_Ankle",
    "R_Ankle", "Spine3", "L_Foot", "R_Foot", "Neck", "L_Collar", "R_Collar", "Head",
    "L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand",
)
PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
NUM_JOINTS = 24

# A commonly used mean SMPL rest skeleton (no one person's body): each joint's offset
# from its parent in metres, Y up, +Z forward, +X to the body's left. Joint 0's entry is
# the pelvis height above the floor in the rest pose: the lowest foot joint touches y=0.
_MEAN_OFFSETS = (
    (0.0, 0.0, 0.0),
    (0.0586, -0.0823, -0.0177), (-0.0603, -0.0905, -0.0135), (0.0044, 0.1244, -0.0384),
    (0.0435, -0.3865, 0.0080), (-0.0433, -0.3837, -0.0048), (0.0045, 0.1380, 0.0268),
    (-0.0148, -0.4269, -0.0374), (0.0191, -0.4200, -0.0346), (-0.0023, 0.0560, 0.0029),
    (0.0411, -0.0603, 0.1220), (-0.0348, -0.0621, 0.1303), (-0.0134, 0.2116, -0.0335),
    (0.0717, 0.1140, -0.0189), (-0.0830, 0.1125, -0.0237), (0.0101, 0.0889, 0.0504),
    (0.1229, 0.0452, -0.0190), (-0.1132, 0.0469, -0.0085), (0.2553, -0.0156, -0.0229),
    (-0.2601, -0.0144, -0.0313), (0.2657, 0.0127, -0.0074), (-0.2691, 0.0068, -0.0060),
    (0.0867, -0.0106, -0.0156), (-0.0888, -0.0087, -0.0101),
)

# Left/right partner of every joint, for mirroring.
MIRROR = tuple(
    JOINT_NAMES.index(n.replace("L_", "#").replace("R_", "L_").replace("#", "R_"))
    for n in JOINT_NAMES
)

FOOT_JOINTS = (7, 8, 10, 11)  # L_Ankle, R_Ankle, L_Foot, R_Foot


@dataclass(frozen=True)
class Skeleton:
    """A joint tree with rest offsets; defaults to SMPL's mean skeleton."""

    names: tuple[str, ...] = JOINT_NAMES
    parents: tuple[int, ...] = PARENTS
    offsets: np.ndarray = field(default_factory=lambda: smpl_offsets())

    def rest_positions(self) -> np.ndarray:
        """World joint positions in the rest pose, pelvis at the origin."""
        pos = np.zeros((len(self.parents), 3))
        for j, p in enumerate(self.parents):
            if p >= 0:
                pos[j] = pos[p] + self.offsets[j]
        return pos

    def scaled(self, factor: float) -> "Skeleton":
        return Skeleton(self.names, self.parents, self.offsets * factor)


def smpl_offsets() -> np.ndarray:
    off = np.array(_MEAN_OFFSETS, dtype=np.float64)
    rest = np.zeros((NUM_JOINTS, 3))
    for j, p in enumerate(PARENTS):
        if p >= 0:
            rest[j] = rest[p] + off[j]
    off[0] = (0.0, -rest[list(FOOT_JOINTS), 1].min(), 0.0)
    return off


def pelvis_height(skeleton: Skeleton | None = None) -> float:
    """Height of the pelvis above the floor in the rest pose (metres)."""
    return float((skeleton or Skeleton()).offsets[0, 1])


def forward_kinematics(local_rot, trans, offsets, parents=PARENTS):
    """World joint positions and rotations.

    local_rot: (..., J, 3, 3) local rotation matrices, joint 0 the global orientation;
    trans: (..., 3) world position of joint 0; offsets: (J, 3) rest offsets from the
    parent. Returns (positions (..., J, 3), world rotations (..., J, 3, 3)).
    Works on numpy arrays or torch tensors.
    """
    xp = rot._xp(local_rot)
    if xp is not np and not isinstance(offsets, xp.Tensor):
        offsets = xp.as_tensor(np.asarray(offsets), dtype=local_rot.dtype, device=local_rot.device)
    world_r = [local_rot[..., 0, :, :]]
    world_p = [trans]
    for j in range(1, len(parents)):
        p = parents[j]
        world_r.append(world_r[p] @ local_rot[..., j, :, :])
        world_p.append(world_p[p] + (world_r[p] @ offsets[j][:, None])[..., 0])
    return rot._stack(xp, world_p, axis=-2), rot._stack(xp, world_r, axis=-3)


def joints_from_poses(poses, trans, skeleton: Skeleton | None = None):
    """World positions (..., 24, 3) from axis-angle poses (..., 24, 3) and trans (..., 3)."""
    skeleton = skeleton or Skeleton()
    pos, _ = forward_kinematics(rot.axis_angle_to_matrix(poses), trans, skeleton.offsets, skeleton.parents)
    return pos
