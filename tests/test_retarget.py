"""Humanoid bone detection and BVH <-> SMPL retargeting.

Synthetic source skeletons are built from a known SMPL motion with other names, rest
poses (T-pose, A-pose, every bone along local +X with a random roll), axes (Z up,
mirrored), units and channel orders, so the retargeted motion can be compared with the
motion that drove them.
"""

import numpy as np
import pytest

from ude_core.motion import rotations as rot
from ude_core.io.bvh import BVH, read_bvh, write_bvh
from ude_core.errors import UDEError
from ude_core.motion.motion import Motion
from ude_core.io.bvh_to_smpl import (bvh_to_motion, detect_mapping, load_bvh_motion, map_bones, motion_to_bvh,
                               plan_retarget, save_bvh_motion, split_name)
from ude_core.motion.skeleton import JOINT_NAMES, PARENTS, Skeleton, forward_kinematics

Z_UP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # SMPL (Y up, +Z forward) -> Blender-like Z up
MIRROR = np.diag([-1.0, 1, 1])  # a left-handed export


def smpl_walk(frames=40, seed=0, fps=30.0, still=(), noise=0.05, neutral_start=True):
    """A plausible SMPL motion: swinging legs and arms, a bending spine, a turning root."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / fps
    ph = 2 * np.pi * t
    p = np.zeros((frames, 24, 3))
    p[:, 1, 0], p[:, 2, 0] = 0.5 * np.sin(ph), -0.5 * np.sin(ph)
    p[:, 4, 0], p[:, 5, 0] = 0.6 * (1 - np.cos(ph)), 0.6 * (1 + np.cos(ph))
    p[:, 16, 2], p[:, 17, 2] = -1.0, 1.0
    p[:, 18, 1], p[:, 19, 1] = -0.4 * (1 + np.sin(ph)), 0.4 * (1 + np.sin(ph))
    p[:, 0, 1] = 0.8 * t
    p[:, 3, 0], p[:, 6, 2], p[:, 9, 1], p[:, 15, 0] = 0.1 * np.sin(ph), 0.1 * np.cos(ph), 0.2 * np.sin(ph), 0.2
    p += rng.normal(scale=noise, size=p.shape)
    if neutral_start:  # frame 0 is the T-pose, as in many mocap files
        p *= np.minimum(1.0, t * 3)[:, None, None]
    p[:, list(still)] = 0
    trans = np.stack([0.3 * t, 0.93 + 0.02 * np.sin(2 * ph), 1.0 * t], -1)
    return Motion(fps, trans, p)


def _align(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), a @ b
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def make_source(motion, names, *, rest="tpose", world=np.eye(3), unit=1.0, order="ZXY", drop=(),
                insert=None, six=False, seed=1):
    """A BVH whose joints move exactly like `motion`'s, with its own rest pose, axes and units.

    Joint j gets world rotation G_j = A W_j S_j^T A^T and its children offsets A S_j e, where
    W_j is SMPL's world rotation, e SMPL's rest offset, A the change of world axes and
    S_j the rotation from SMPL's rest bone frame to this file's rest bone frame.
    drop: SMPL joints left out (their local rotation in `motion` must be identity);
    insert: {SMPL joint: name} adds a zero-length joint above it (like CMU's lhipjoint).
    """
    rng = np.random.default_rng(seed)
    insert = insert or {}
    keep = [j for j in range(24) if j not in drop]

    def kept_parent(j):
        p = PARENTS[j]
        while p in drop:
            p = PARENTS[p]
        return p

    rest_p = Skeleton().rest_positions()
    kids = {j: [k for k in keep if kept_parent(k) == j] for j in keep}
    S = {j: np.eye(3) for j in range(24)}
    if rest == "apose":
        for j in (16, 18, 20, 22):
            S[j] = rot.axis_angle_to_matrix(np.array([0, 0, -np.pi / 4]))
        for j in (17, 19, 21, 23):
            S[j] = rot.axis_angle_to_matrix(np.array([0, 0, np.pi / 4]))
    elif rest == "xbones":
        chain = {3, 4, 5, 7, 8, 10, 11, 12, 15, 16, 17, 18, 19, 20, 21, 22, 23}
        for j in keep:
            if kids[j]:
                c = max(kids[j], key=lambda k: (k in chain, -k))
                prim = rest_p[c] - rest_p[j]
            else:
                prim = rest_p[j] - rest_p[PARENTS[j]] if j else np.array([0.0, 1, 0])
            roll = rot.axis_angle_to_matrix(np.array([rng.uniform(-np.pi, np.pi), 0, 0]))
            S[j] = roll @ _align(prim, world.T @ np.array([1.0, 0, 0]))
    _, W = forward_kinematics(rot.axis_angle_to_matrix(motion.poses.astype(np.float64)),
                              motion.trans.astype(np.float64), Skeleton().offsets)
    # Source joints: (name, SMPL joint whose rotation it carries, source parent, SMPL rest offset)
    joints, index = [], {}
    for j in keep:
        p = kept_parent(j)
        if p < 0:
            joints.append((names[j], j, -1, None))
        else:
            parent = index[p]
            if j in insert:  # carries the parent's rotation, sits on the parent
                joints.append((insert[j], p, parent, np.zeros(3)))
                parent = len(joints) - 1
            joints.append((names[j], j, parent, rest_p[j] - rest_p[p]))
        index[j] = len(joints) - 1
    offsets, channels, cols = [], [], []
    rotch = tuple(a + "rotation" for a in order)

    def world_rot(w):
        return world @ W[:, w] @ S[w].T @ world.T

    for name, w, parent, off in joints:
        if parent < 0:
            offsets.append(unit * world @ np.array([0.0, 0.9, 0.0]))
            local = world_rot(w)
        else:
            owner = joints[parent][1]
            offsets.append(unit * world @ S[owner] @ off)
            local = np.swapaxes(world_rot(owner), -1, -2) @ world_rot(w)
        euler = rot.matrix_to_euler(local, order)
        if parent < 0:
            channels.append(("Xposition", "Yposition", "Zposition") + rotch)
            cols += [unit * motion.trans.astype(np.float64) @ world.T, euler]
        elif six:  # position channels after the rotations, equal to the offsets (Bandai style)
            channels.append(rotch + ("Xposition", "Yposition", "Zposition"))
            cols += [euler, np.broadcast_to(offsets[-1], euler.shape)]
        else:
            channels.append(rotch)
            cols.append(euler)
    ends = []
    for j in keep:
        if kids[j]:
            continue
        d = 0.5 * (rest_p[j] - rest_p[PARENTS[j]])
        d = np.array([0, 0.1, 0.0]) if j == 15 else np.array([0, 0, 0.05]) if j in (10, 11) else d
        lost = [k for k in range(24) if PARENTS[k] == j and k in drop]
        if lost:  # a dropped hand or toe: the tip shows where it was
            d = rest_p[lost[0]] - rest_p[j]
        ends.append((index[j], unit * world @ S[j] @ d))
    return BVH([n for n, *_ in joints], [p for *_, p, _ in joints], np.array(offsets), channels, 1 / motion.fps,
               np.concatenate(cols, 1), ends)


MIXAMO = ["mixamorig:" + n for n in (
    "Hips", "LeftUpLeg", "RightUpLeg", "Spine", "LeftLeg", "RightLeg", "Spine1", "LeftFoot", "RightFoot",
    "Spine2", "LeftToeBase", "RightToeBase", "Neck", "LeftShoulder", "RightShoulder", "Head", "LeftArm",
    "RightArm", "LeftForeArm", "RightForeArm", "LeftHand", "RightHand", "LeftHandMiddle1", "RightHandMiddle1")]
DAZ = ["hip", "lThigh", "rThigh", "abdomen", "lShin", "rShin", "abdomen2", "lFoot", "rFoot", "chest", "lToe",
       "rToe", "neck", "lCollar", "rCollar", "head", "lShldr", "rShldr", "lForeArm", "rForeArm", "lHand",
       "rHand", "lMid1", "rMid1"]
CC = ["CC_Base_Hip", "CC_Base_L_Thigh", "CC_Base_R_Thigh", "CC_Base_Waist", "CC_Base_L_Calf", "CC_Base_R_Calf",
      "CC_Base_Spine01", "CC_Base_L_Foot", "CC_Base_R_Foot", "CC_Base_Spine02", "CC_Base_L_ToeBase",
      "CC_Base_R_ToeBase", "CC_Base_NeckTwist01", "CC_Base_L_Clavicle", "CC_Base_R_Clavicle", "CC_Base_Head",
      "CC_Base_L_Upperarm", "CC_Base_R_Upperarm", "CC_Base_L_Forearm", "CC_Base_R_Forearm", "CC_Base_L_Hand",
      "CC_Base_R_Hand", "CC_Base_L_Mid1", "CC_Base_R_Mid1"]
BANDAI = ["Hips", "UpperLeg_L", "UpperLeg_R", "Spine", "LowerLeg_L", "LowerLeg_R", "Spine1", "Foot_L", "Foot_R",
          "Chest", "Toes_L", "Toes_R", "Neck", "Shoulder_L", "Shoulder_R", "Head", "UpperArm_L", "UpperArm_R",
          "LowerArm_L", "LowerArm_R", "Hand_L", "Hand_R", "Finger_L", "Finger_R"]
CMU = ["hip", "lfemur", "rfemur", "lowerback", "ltibia", "rtibia", "upperback", "lfoot", "rfoot", "thorax",
       "ltoes", "rtoes", "upperneck", "lclavicle", "rclavicle", "head", "lhumerus", "rhumerus", "lradius",
       "rradius", "lwrist", "rwrist", "lhand", "rhand"]
SCHEMES = {"smpl": list(JOINT_NAMES), "mixamo": MIXAMO, "daz": DAZ, "cc": CC, "bandai": BANDAI, "cmu": CMU}


def bone_angles(a, b):
    """Largest angle (degrees) between matching SMPL bones of two joint arrays (T, 24, 3)."""
    out = []
    for j in range(1, 24):
        u, v = a[:, j] - a[:, PARENTS[j]], b[:, j] - b[:, PARENTS[j]]
        c = (u * v).sum(-1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
        out.append(np.degrees(np.arccos(np.clip(c, -1, 1))).max())
    return np.array(out)


# --- names --------------------------------------------------------------------------------

@pytest.mark.parametrize("name, expected", [
    ("mixamorig:LeftUpLeg", ("L", "upleg")), ("mixamorig1:RightHand", ("R", "hand")),
    ("CC_Base_L_Thigh", ("L", "thigh")), ("lfemur", ("L", "femur")), ("lowerback", (None, "lowerback")),
    ("rShldr", ("R", "shldr")), ("UpperLeg_L", ("L", "upperleg")), ("L_Hip", ("L", "hip")),
    ("thigh.L.001", ("L", "thigh")), ("DEF-upper_arm.L", ("L", "upperarm")), ("Bip01 L Thigh", ("L", "thigh")),
    ("LHipJoint", (None, "lhipjoint")), ("HeadTop_End", (None, "headtopend")), ("lowerneck", (None, "lowerneck")),
])
def test_split_name(name, expected):
    assert split_name(name) == expected


def tree(text):
    """names, parents from an indented list (one space per level)."""
    names, parents, stack = [], [], []
    for line in text.strip("\n").split("\n"):
        depth = len(line) - len(line.lstrip(" "))
        del stack[depth:]
        names.append(line.strip())
        parents.append(stack[-1] if stack else -1)
        stack.append(len(names) - 1)
    return names, parents


CMU_TREE = """
hip
 lhipjoint
  lfemur
   ltibia
    lfoot
     ltoes
 rhipjoint
  rfemur
   rtibia
    rfoot
     rtoes
 lowerback
  upperback
   thorax
    lowerneck
     upperneck
      head
    lclavicle
     lhumerus
      lradius
       lwrist
        lhand
         lfingers
        lthumb
    rclavicle
     rhumerus
      rradius
       rwrist
        rhand
"""
CGSPEED_TREE = """
Hips
 LHipJoint
  LeftUpLeg
   LeftLeg
    LeftFoot
     LeftToeBase
 RHipJoint
  RightUpLeg
   RightLeg
    RightFoot
 LowerBack
  Spine
   Spine1
    Neck
     Neck1
      Head
    LeftShoulder
     LeftArm
      LeftForeArm
       LeftHand
        LeftFingerBase
        LThumb
    RightShoulder
     RightArm
      RightForeArm
       RightHand
"""
DAZ_TREE = """
hip
 abdomen
  chest
   neck
    head
     leftEye
     rightEye
   rCollar
    rShldr
     rForeArm
      rHand
       rThumb1
       rMid1
   lCollar
    lShldr
     lForeArm
      lHand
 rButtock
  rThigh
   rShin
    rFoot
 lButtock
  lThigh
   lShin
    lFoot
"""
CC_TREE = """
RL_BoneRoot
 CC_Base_Hip
  CC_Base_Pelvis
   CC_Base_L_Thigh
    CC_Base_L_Calf
     CC_Base_L_Foot
      CC_Base_L_ToeBaseShareBone
      CC_Base_L_ToeBase
     CC_Base_L_CalfTwist01
     CC_Base_L_KneeShareBone
    CC_Base_L_ThighTwist01
   CC_Base_R_Thigh
    CC_Base_R_ThighTwist01
    CC_Base_R_Calf
     CC_Base_R_Foot
      CC_Base_R_ToeBase
  CC_Base_Waist
   CC_Base_Spine01
    CC_Base_Spine02
     CC_Base_NeckTwist01
      CC_Base_NeckTwist02
       CC_Base_Head
        CC_Base_L_Eye
     CC_Base_L_Clavicle
      CC_Base_L_Upperarm
       CC_Base_L_Forearm
        CC_Base_L_ForearmTwist01
        CC_Base_L_Hand
       CC_Base_L_UpperarmTwist01
     CC_Base_R_Clavicle
      CC_Base_R_Upperarm
       CC_Base_R_UpperarmTwist01
       CC_Base_R_Forearm
        CC_Base_R_Hand
     CC_Base_R_RibsTwist
"""
BANDAI_TREE = """
joint_Root
 Hips
  Spine
   Chest
    Neck
     Head
    Shoulder_L
     UpperArm_L
      LowerArm_L
       Hand_L
    Shoulder_R
     UpperArm_R
      LowerArm_R
       Hand_R
  UpperLeg_L
   LowerLeg_L
    Foot_L
     Toes_L
  UpperLeg_R
   LowerLeg_R
    Foot_R
     Toes_R
"""
MIXAMO_TREE = """
mixamorig1:Hips
 mixamorig1:Spine
  mixamorig1:Spine1
   mixamorig1:Spine2
    mixamorig1:Neck
     mixamorig1:Head
      mixamorig1:HeadTop_End
    mixamorig1:LeftShoulder
     mixamorig1:LeftArm
      mixamorig1:LeftForeArm
       mixamorig1:LeftHand
        mixamorig1:LeftHandIndex1
    mixamorig1:RightShoulder
     mixamorig1:RightArm
      mixamorig1:RightForeArm
       mixamorig1:RightHand
 mixamorig1:LeftUpLeg
  mixamorig1:LeftLeg
   mixamorig1:LeftFoot
    mixamorig1:LeftToeBase
     mixamorig1:LeftToe_End
 mixamorig1:RightUpLeg
  mixamorig1:RightLeg
   mixamorig1:RightFoot
"""
UE_TREE = """
root
 pelvis
  spine_01
   spine_02
    spine_03
     neck_01
      head
     clavicle_l
      upperarm_l
       upperarm_twist_01_l
       lowerarm_l
        hand_l
     clavicle_r
      upperarm_r
       lowerarm_r
        hand_r
  thigh_l
   calf_l
    foot_l
     ball_l
  thigh_r
   calf_r
    foot_r
"""
RIGIFY_TREE = """
DEF-spine
 DEF-spine.001
  DEF-spine.002
   DEF-spine.003
    DEF-spine.004
     DEF-spine.006
    DEF-shoulder.L
     DEF-upper_arm.L
      DEF-upper_arm.L.001
       DEF-forearm.L
        DEF-hand.L
    DEF-shoulder.R
     DEF-upper_arm.R
      DEF-forearm.R
       DEF-hand.R
 DEF-thigh.L
  DEF-thigh.L.001
   DEF-shin.L
    DEF-foot.L
     DEF-toe.L
 DEF-thigh.R
  DEF-shin.R
   DEF-foot.R
"""


@pytest.mark.parametrize("text, expected", [
    (CMU_TREE, dict(Pelvis="hip", L_Hip="lfemur", L_Knee="ltibia", L_Ankle="lfoot", L_Foot="ltoes",
                    Spine1="lowerback", Spine2="upperback", Spine3="thorax", Neck="upperneck", Head="head",
                    L_Collar="lclavicle", L_Shoulder="lhumerus", L_Elbow="lradius", L_Wrist="lwrist",
                    R_Wrist="rwrist")),
    (CGSPEED_TREE, dict(Pelvis="Hips", L_Hip="LeftUpLeg", L_Knee="LeftLeg", L_Ankle="LeftFoot",
                        L_Foot="LeftToeBase", Spine3="Spine1", Neck="Neck", L_Collar="LeftShoulder",
                        L_Shoulder="LeftArm", L_Wrist="LeftHand")),
    (DAZ_TREE, dict(Pelvis="hip", R_Hip="rThigh", R_Knee="rShin", R_Ankle="rFoot", Spine1="abdomen",
                    Spine3="chest", Neck="neck", R_Collar="rCollar", R_Shoulder="rShldr", R_Elbow="rForeArm",
                    R_Wrist="rHand")),
    (CC_TREE, dict(Pelvis="CC_Base_Hip", L_Hip="CC_Base_L_Thigh", L_Knee="CC_Base_L_Calf",
                   L_Ankle="CC_Base_L_Foot", L_Foot="CC_Base_L_ToeBase", Spine1="CC_Base_Waist",
                   Spine2="CC_Base_Spine01", Spine3="CC_Base_Spine02", Neck="CC_Base_NeckTwist01",
                   Head="CC_Base_Head", L_Shoulder="CC_Base_L_Upperarm", L_Elbow="CC_Base_L_Forearm",
                   L_Wrist="CC_Base_L_Hand", R_Elbow="CC_Base_R_Forearm")),
    (BANDAI_TREE, dict(Pelvis="Hips", Spine1="Spine", Spine3="Chest", Neck="Neck", L_Collar="Shoulder_L",
                       L_Shoulder="UpperArm_L", L_Elbow="LowerArm_L", L_Wrist="Hand_L", L_Hip="UpperLeg_L",
                       L_Knee="LowerLeg_L", L_Ankle="Foot_L", L_Foot="Toes_L")),
    (MIXAMO_TREE, dict(Pelvis="mixamorig1:Hips", Spine1="mixamorig1:Spine", Spine2="mixamorig1:Spine1",
                       Spine3="mixamorig1:Spine2", L_Collar="mixamorig1:LeftShoulder",
                       L_Shoulder="mixamorig1:LeftArm", L_Foot="mixamorig1:LeftToeBase", Head="mixamorig1:Head")),
    (UE_TREE, dict(Pelvis="pelvis", Spine3="spine_03", L_Collar="clavicle_l", L_Shoulder="upperarm_l",
                   L_Elbow="lowerarm_l", L_Knee="calf_l", L_Foot="ball_l", Neck="neck_01")),
    (RIGIFY_TREE, dict(Pelvis="DEF-spine", L_Hip="DEF-thigh.L", L_Knee="DEF-shin.L", L_Collar="DEF-shoulder.L",
                       L_Shoulder="DEF-upper_arm.L", L_Wrist="DEF-hand.L", Head="DEF-spine.006")),
])
def test_map_bones_on_real_naming_schemes(text, expected):
    names, parents = tree(text)
    if "lowerneck" in names:  # CMU's lowerneck sits on the thorax: give it no length
        offsets = np.ones((len(names), 3))
        offsets[names.index("lowerneck")] = 0
        got = map_bones(names, parents, offsets=offsets)
    else:
        got = map_bones(names, parents)
    assert {k: names[got[k]] for k in expected} == expected
    if text is DAZ_TREE:
        assert "Spine2" not in got and "L_Foot" not in got


def test_detect_mapping_with_and_without_the_tree():
    names, parents = tree(DAZ_TREE)
    assert detect_mapping(names, parents) == map_bones(names, parents)
    by_name = detect_mapping(names)  # names only: limbs and head, no pelvis or spine
    assert names[by_name["L_Shoulder"]] == "lShldr" and names[by_name["Head"]] == "head"
    assert "Pelvis" not in by_name
    assert detect_mapping(["prop", "camera"]) == {}


def test_rigify_head_by_name_and_missing_bones_are_listed():
    names, parents = tree(RIGIFY_TREE.replace("DEF-spine.006", "DEF-head"))
    assert names[map_bones(names, parents)["Head"]] == "DEF-head"
    names, parents = tree(MIXAMO_TREE.replace("mixamorig1:LeftLeg", "mixamorig1:LeftShin2x")
                          .replace("mixamorig1:RightHand", "mixamorig1:RightPaw"))
    with pytest.raises(UDEError, match=r"^walk\.bvh: .*L_Knee \(knee.*R_Wrist \(hand") as info:
        map_bones(names, parents, "walk.bvh")
    assert "R_Knee" not in str(info.value)


def test_arms_must_branch_from_a_spine():
    names, parents = tree("""
hips
 head
 thigh_l
  calf_l
   foot_l
 thigh_r
  calf_r
   foot_r
 upperarm_l
  lowerarm_l
   hand_l
 upperarm_r
  lowerarm_r
   hand_r
""")
    with pytest.raises(UDEError, match="no spine"):
        map_bones(names, parents, "odd.bvh")


# --- retargeting synthetic files ----------------------------------------------------------

@pytest.mark.parametrize("scheme", list(SCHEMES))
@pytest.mark.parametrize("rest, world, unit, order", [
    ("tpose", np.eye(3), 1.0, "ZXY"),
    ("apose", Z_UP, 100.0, "XYZ"),
    ("xbones", np.eye(3), 100.0, "ZXY"),
    ("tpose", MIRROR, 1000.0, "YZX"),
    ("xbones", Z_UP @ MIRROR, 1.0 / 0.0254, "ZYX"),
])
def test_retarget_reproduces_the_driving_motion(scheme, rest, world, unit, order):
    motion = smpl_walk(30, seed=len(scheme))
    src = make_source(motion, SCHEMES[scheme], rest=rest, world=world, unit=unit, order=order,
                      six=scheme == "bandai", seed=len(scheme) + 1)
    out = bvh_to_motion(src)
    want = motion.joints().astype(np.float64)
    got = out.joints().astype(np.float64)
    assert out.fps == 30.0 and out.num_frames == 30
    # Same skeleton, so the same world joint positions and directions, whatever the file's
    # rest pose, axes, handedness or units; left stays left.
    assert bone_angles(got, want).max() < 0.1
    assert np.abs(got - want).max() < 1e-3
    plan = plan_retarget(src)
    assert plan.unit_name == {1.0: "m", 100.0: "cm", 1000.0: "mm"}.get(unit, "inch")
    assert np.sign(np.linalg.det(plan.axes)) == np.sign(np.linalg.det(world))


@pytest.mark.parametrize("rest", ["tpose", "xbones"])
def test_reference_frame_that_is_not_a_tpose(rest):
    # The file's rest is unusable (xbones) and no frame is a T-pose: the reference is the
    # most upright frame, whose pelvis is taken to be level and whose twists are guessed,
    # so allow a few degrees (the driving motion tilts the pelvis by up to 2 degrees).
    for seed in range(3):
        motion = smpl_walk(30, seed=seed, neutral_start=False, noise=0.02)
        src = make_source(motion, BANDAI, rest=rest, unit=100.0, six=True)
        got = bvh_to_motion(src).joints().astype(np.float64)
        want = motion.joints().astype(np.float64)
        if rest == "tpose":  # the rest pose is the reference: exact
            assert bone_angles(got, want).max() < 0.1
        assert bone_angles(got, want).max() < 3.0
        assert np.abs(got - want).max() < 0.01


def test_rest_pose_upright_but_the_clip_is_z_up():
    # A Y-up T-pose rest whose root rotation lays the whole clip into a Z-up world
    # (as some AMASS exports do): up comes from the clip, not from the rest pose.
    motion = smpl_walk(30, seed=2)
    y_to_z = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    mats = rot.axis_angle_to_matrix(motion.poses.astype(np.float64))
    mats[:, 0] = y_to_z @ mats[:, 0]
    z_up = Motion(motion.fps, motion.trans @ y_to_z.T, rot.matrix_to_axis_angle(mats))
    src = make_source(z_up, MIXAMO, unit=100.0)
    assert plan_retarget(src).ref_frame is None  # the rest pose is still the reference
    np.testing.assert_allclose(bvh_to_motion(src).joints(), motion.joints(), atol=1e-4)


def test_missing_optional_joints_keep_identity_rotations():
    # No Spine2, neck, collars, toes or hand bones: those SMPL joints get identity locals,
    # which is exactly what the driving motion had there.
    drop = (6, 12, 13, 14, 10, 11, 22, 23)
    motion = smpl_walk(30, seed=3, still=drop)
    for rest in ("tpose", "xbones"):
        src = make_source(motion, DAZ, drop=drop, rest=rest, unit=100.0)
        assert len(src.names) == 16
        out = bvh_to_motion(src)
        np.testing.assert_allclose(out.joints(), motion.joints(), atol=1e-3)
        np.testing.assert_allclose(out.poses[:, list(drop)], 0, atol=1e-4)


def test_no_spine_bone_between_pelvis_and_chest():
    motion = smpl_walk(20, seed=4, still=(3, 6))
    src = make_source(motion, MIXAMO, drop=(3, 6), rest="apose")
    np.testing.assert_allclose(bvh_to_motion(src).joints(), motion.joints(), atol=1e-3)


def test_zero_length_joints_like_cmu():
    # CMU-style extra joints of no length (lhipjoint, lowerneck, lhand) between mapped bones.
    motion = smpl_walk(20, seed=5)
    src = make_source(motion, CMU, insert={1: "lhipjoint", 2: "rhipjoint", 12: "lowerneck", 3: "lowerback2"},
                      unit=1 / 0.056444, rest="tpose")
    assert "lowerneck" in src.names
    plan = plan_retarget(src)
    assert plan.unit_name == "cmu" and plan.names["Neck"] == "upperneck"
    np.testing.assert_allclose(bvh_to_motion(src).joints(), motion.joints(), atol=1e-3)


def test_left_is_left_after_canonicalize():
    motion = smpl_walk(30, seed=6)
    for world in (np.eye(3), MIRROR, Z_UP @ MIRROR):
        out = bvh_to_motion(make_source(motion, MIXAMO, world=world, unit=100.0)).canonicalize()
        j = out.joints()
        # Frame 0 is the T-pose facing +Z: every left joint at +X of its right twin.
        for name in ("Hip", "Knee", "Ankle", "Collar", "Shoulder", "Elbow", "Wrist", "Hand"):
            a, b = JOINT_NAMES.index("L_" + name), JOINT_NAMES.index("R_" + name)
            assert j[0, a, 0] > j[0, b, 0] + 0.05
        assert (j[0, [10, 11], 2] > j[0, [7, 8], 2]).all()  # toes in front of the ankles
        assert abs(j[:, [7, 8, 10, 11], 1].min()) < 1e-5  # lowest foot on the floor


def test_fps_override_and_frame_time_rounding():
    motion = smpl_walk(10)
    src = make_source(motion, MIXAMO)
    src.frame_time = 0.0083333
    assert bvh_to_motion(src).fps == 120.0
    assert bvh_to_motion(src, fps=60).fps == 60.0
    src.frame_time = 1 / 29.97
    assert abs(bvh_to_motion(src).fps - 29.97) < 1e-6


def test_scale_override():
    motion = smpl_walk(10)
    src = make_source(motion, MIXAMO, unit=100.0)
    out = bvh_to_motion(src, scale=0.02)  # as if the file were in units of 2 cm
    np.testing.assert_allclose(out.trans, motion.trans * 2, atol=1e-5)
    with pytest.raises(UDEError, match="scale"):
        bvh_to_motion(src, scale=-1.0)


def test_no_frames_and_bad_reference_frame():
    src = make_source(smpl_walk(5), MIXAMO)
    with pytest.raises(UDEError, match="reference frame 9"):
        bvh_to_motion(src, ref_frame=9)
    src.motion = src.motion[:0]
    with pytest.raises(UDEError, match="no frames"):
        bvh_to_motion(src)


# --- Motion -> BVH ------------------------------------------------------------------------

@pytest.mark.parametrize("unit, order", [("m", "ZXY"), ("cm", "XYZ"), ("mm", "YZX")])
def test_motion_to_bvh_round_trip(tmp_path, unit, order):
    motion = smpl_walk(25, seed=8, noise=0.3)
    path = tmp_path / "clip.bvh"
    save_bvh_motion(motion, path, unit=unit, order=order)
    bvh = read_bvh(path)
    assert bvh.names[0] == "Pelvis" and len(bvh.names) == 24
    assert bvh.channels[0] == ("Xposition", "Yposition", "Zposition") + tuple(a + "rotation" for a in order)
    assert all(len(c) == 3 for c in bvh.channels[1:])
    k = {"m": 1.0, "cm": 100.0, "mm": 1000.0}[unit]
    # The file's own forward kinematics is the motion's, in the file's unit.
    pos, _ = bvh.fk()
    want = motion.joints().astype(np.float64)
    np.testing.assert_allclose(pos / k, want[:, [JOINT_NAMES.index(n) for n in bvh.names]], atol=1e-4)
    # Reading it back as a Motion gives the same joints and rotations.
    back = load_bvh_motion(path)
    assert back.fps == motion.fps
    np.testing.assert_allclose(back.joints(), want, atol=1e-4)
    same = rot.axis_angle_to_matrix(back.poses.astype(np.float64)) - rot.axis_angle_to_matrix(
        motion.poses.astype(np.float64))
    assert np.abs(same).max() < 1e-4


def test_motion_to_bvh_rest_pose_stands_on_the_floor():
    bvh = motion_to_bvh(smpl_walk(3), unit="cm")
    rest = bvh.rest_positions()
    feet = [bvh.names.index(n) for n in ("L_Ankle", "R_Ankle", "L_Foot", "R_Foot")]
    assert abs(rest[feet, 1].min()) < 1e-6
    assert len(bvh.end_sites) == 5  # head, hands, toes
    with pytest.raises(UDEError):
        motion_to_bvh(smpl_walk(3), order="XXY")
    with pytest.raises(UDEError):
        motion_to_bvh(smpl_walk(3), unit="furlong")


def test_motion_file_round_trip_keeps_euler_continuity(tmp_path):
    motion = smpl_walk(60, seed=9)
    motion.poses[:, 0, 1] = np.linspace(0, 4 * np.pi, 60)  # two full turns
    bvh = motion_to_bvh(motion)
    yaw = bvh.motion[:, 4]  # Pelvis Xrotation column for ZXY: Z 3, X 4, Y 5
    assert np.abs(np.diff(bvh.motion[:, 3:6], axis=0)).max() < 60  # no 360-degree jumps
    assert yaw.shape == (60,)
    write_bvh(tmp_path / "spin.bvh", bvh)
    np.testing.assert_allclose(load_bvh_motion(tmp_path / "spin.bvh").joints(), motion.joints(), atol=1e-4)
