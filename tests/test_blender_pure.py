"""The add-on's pure layers (no bpy): retargeting maths, mapping presets, timeline, worker."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from ude_blender.pure import mapping as mp
from ude_blender.pure import rig_retarget as retarget, smpl_rig, timeline, worker
from ude_core.motion import rotations as rot
from ude_core.errors import UDEError
from ude_core.motion.skeleton import JOINT_NAMES, PARENTS, Skeleton, forward_kinematics

PRESETS = mp.load_presets(mp.bundled_dir())


# --- a numpy model of Blender's pose evaluation ------------------------------------------

def matrix_from_roll(head, tail, roll):
    """Blender's bone rest matrix from head, tail and roll (bone Y along head->tail)."""
    y = (tail - head) / np.linalg.norm(tail - head)
    # Blender's vec_roll_to_mat3: rotate +Y onto y by the smallest turn, then roll about y.
    base = retarget.rotation_between(np.array([0.0, 1, 0]), y)
    m = rot.axis_angle_to_matrix(y * roll) @ base
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = m, head
    return out


def build_rig(heads, tails, parents, rolls, names):
    rest = np.stack([matrix_from_roll(h, t, r) for h, t, r in zip(heads, tails, rolls)])
    return retarget.Rig(tuple(names), tuple(parents), rest, tails)


def pose_heads(rig, basis: dict[int, np.ndarray], root_loc=None, root=None):
    """Armature-space heads of every bone for one frame: pose = pose_p rest_p^-1 rest_b basis_b."""
    n = len(rig.names)
    pose = [None] * n
    for b in sorted(range(n), key=lambda b: len(rig.ancestors(b))):
        local = np.eye(4)
        if b in basis:
            local[:3, :3] = basis[b]
        if b == root and root_loc is not None:
            local[:3, 3] = root_loc
        p = rig.parents[b]
        parent = pose[p] @ np.linalg.inv(rig.rest[p]) if p >= 0 else np.eye(4)
        pose[b] = parent @ rig.rest[b] @ local
    return np.array([m[:3, 3] for m in pose])


def smpl_like_rig(scale=1.0, a_pose=False, seed=0, y_up=False):
    joints = smpl_rig.rest_joints() * scale
    if a_pose:
        for side, chain, sign in (("L", (16, 18, 20, 22), -1), ("R", (17, 19, 21, 23), 1)):
            turn = rot.axis_angle_to_matrix(np.array([0, 0, sign * np.pi / 4]))
            pivot = joints[chain[0]].copy()
            for j in chain[1:]:
                joints[j] = pivot + turn @ (joints[j] - pivot)
    heads, tails = smpl_rig.bone_layout(joints)
    if y_up:  # back to Y up, like a Mixamo FBX's armature space
        heads, tails = heads @ retarget.Y_UP_TO_Z_UP, tails @ retarget.Y_UP_TO_Z_UP
    rolls = np.random.default_rng(seed).uniform(-np.pi, np.pi, 24)
    return build_rig(heads, tails, PARENTS, rolls, [f"bone_{n}" for n in JOINT_NAMES])


def random_motion(t=12, seed=1):
    rng = np.random.default_rng(seed)
    poses = rng.normal(scale=0.5, size=(t, 24, 3))
    trans = np.c_[rng.normal(size=t) * 0.2, 0.9 + rng.normal(size=t) * 0.05, rng.normal(size=t) * 0.2]
    return poses, trans


@pytest.mark.parametrize("a_pose,y_up,scale", [(False, False, 1.0), (True, False, 1.2), (True, True, 100.0)])
def test_limb_directions_match_smpl(a_pose, y_up, scale):
    rig = smpl_like_rig(scale, a_pose, y_up=y_up)
    bones = {n: f"bone_{n}" for n in JOINT_NAMES}
    p = retarget.plan(rig, bones)
    expected_frame = np.eye(3) if y_up else retarget.Y_UP_TO_Z_UP
    np.testing.assert_allclose(p.frame, expected_frame, atol=1e-12)
    assert p.scale == pytest.approx(scale, rel=1e-6)
    poses, trans = random_motion()
    s = retarget.solve(p, poses, trans)
    pos, _ = forward_kinematics(rot.axis_angle_to_matrix(poses), trans, Skeleton().offsets)
    for t in range(len(poses)):
        heads = pose_heads(rig, {b: m[t] for b, m in s.basis.items()}, s.location[t], p.root)
        for j in range(1, 22):
            c = retarget.main_child(j)
            if c is None:
                continue
            d, e = heads[c] - heads[j], expected_frame @ (pos[t, c] - pos[t, j])
            cos = d @ e / np.linalg.norm(d) / np.linalg.norm(e)
            assert cos > np.cos(np.radians(0.01)), (t, JOINT_NAMES[j])
        # root motion: the pelvis moves as SMPL's, scaled to the rig
        want = rig.heads[0] + expected_frame @ ((trans[t] - [0, Skeleton().offsets[0, 1], 0]) * scale)
        np.testing.assert_allclose(heads[0], want, atol=1e-9 * scale)


def test_smpl_rig_needs_no_alignment_and_in_place_stays_put():
    rig = smpl_like_rig()
    p = retarget.plan(rig, {n: f"bone_{n}" for n in JOINT_NAMES})
    for a in p.align.values():
        np.testing.assert_allclose(a, np.eye(3), atol=1e-9)
    poses, trans = random_motion()
    s = retarget.solve(p, poses, trans, in_place=True)
    heads = [pose_heads(rig, {b: m[t] for b, m in s.basis.items()}, s.location[t], p.root)[0] for t in range(len(poses))]
    heads = np.array(heads)
    np.testing.assert_allclose(heads[:, :2], np.broadcast_to(heads[:1, :2], heads[:, :2].shape), atol=1e-9)  # no travel
    assert np.ptp(heads[:, 2]) > 0.01  # still goes up and down


def test_fewer_spine_bones_point_at_the_next_mapped_joint():
    # Drop Spine2: a rig with two spine bones; the unmapped bone is held at rest.
    rig = smpl_like_rig()
    names = list(rig.names)
    bones = {n: f"bone_{n}" for n in JOINT_NAMES if n not in ("Spine2", "L_Hand", "R_Hand")}
    p = retarget.plan(rig, bones)
    assert rig.index("bone_Spine2") in p.hold
    poses, trans = random_motion(4)
    s = retarget.solve(p, poses, trans)
    pos, _ = forward_kinematics(rot.axis_angle_to_matrix(poses), trans, Skeleton().offsets)
    heads = pose_heads(rig, {b: m[0] for b, m in s.basis.items()}, s.location[0], p.root)
    # Spine1's bone now points at Spine3, the next mapped joint
    d = heads[names.index("bone_Spine3")] - heads[names.index("bone_Spine1")]
    e = retarget.Y_UP_TO_Z_UP @ (pos[0, 9] - pos[0, 3])
    # (SMPL bends at Spine2 too, so only roughly)
    assert d @ e / np.linalg.norm(d) / np.linalg.norm(e) > np.cos(np.radians(45))


def test_plan_errors_are_one_line():
    rig = smpl_like_rig()
    with pytest.raises(UDEError, match="no bone for the Pelvis"):
        retarget.plan(rig, {"L_Hip": "bone_L_Hip"})
    with pytest.raises(UDEError, match="no bone named"):
        retarget.plan(rig, {"Pelvis": "nope"})
    with pytest.raises(UDEError, match="mapped to both"):
        retarget.plan(rig, {"Pelvis": "bone_Pelvis", "Spine1": "bone_Pelvis"})
    with pytest.raises(UDEError, match="which way the rig faces"):
        retarget.plan(rig, {"Pelvis": "bone_Pelvis", "Spine1": "bone_Spine1"})


def test_blender_euler_and_quaternion_channels():
    rng = np.random.default_rng(0)
    mats = rot.axis_angle_to_matrix(rng.normal(size=(50, 3)))
    for mode in retarget.EULER_MODES:
        (cx, cy, cz) = retarget.rotation_channels("b", mode, mats)
        x, y, z = cx.values, cy.values, cz.values
        axes = {"X": x, "Y": y, "Z": z}
        # Blender's euler 'XYZ' applies X, then Y, then Z: R = Rz Ry Rx
        r = np.broadcast_to(np.eye(3), mats.shape).copy()
        for axis in mode:
            aa = np.zeros((50, 3))
            aa[:, "XYZ".index(axis)] = axes[axis]
            r = rot.axis_angle_to_matrix(aa) @ r
        np.testing.assert_allclose(r, mats, atol=1e-9)
    # quaternion channels never jump hemispheres between neighbouring keys
    slow = rot.axis_angle_to_matrix(np.linspace(0, 2 * np.pi, 40)[:, None] * [0, 0, 1.0])
    q = np.stack([c.values for c in retarget.rotation_channels("b", "QUATERNION", slow)], 1)
    assert (np.sum(q[1:] * q[:-1], 1) > 0).all()


def test_channels_data_paths_escape_names():
    c = retarget.Channel('odd "name"\\x', "location", 0, np.zeros(1))
    assert c.data_path == 'pose.bones["odd \\"name\\"\\\\x"].location'
    assert retarget.Channel("torso", '["head_follow"]', 0, np.ones(1)).data_path == 'pose.bones["torso"]["head_follow"]'


# --- mapping presets ----------------------------------------------------------------------

def _mixamo_names(prefix):
    return [prefix + n for n in mp.load_preset(mp.bundled_dir() / "mixamo.json").bones.values()] + \
           [prefix + "LeftHandIndex1", prefix + "HeadTop_End"]


@pytest.mark.parametrize("prefix", ["mixamorig:", "mixamorig1:", "", "mixamorig_", "Character1:mixamorig:"])
def test_detect_mixamo_with_or_without_prefix(prefix):
    names = _mixamo_names(prefix)
    m = mp.detect(names, PRESETS)
    assert m.preset == "mixamo" and len(m.bones) == 22
    assert m.bones["Pelvis"] == prefix + "Hips" and m.bones["Spine3"] == prefix + "Spine2"
    assert m.bones["L_Wrist"] == prefix + "LeftHand"


@pytest.mark.parametrize("key,expect", [
    ("rigify_metarig", {"Pelvis": "spine", "Head": "spine.006", "L_Elbow": "forearm.L"}),
    ("ue5_manny", {"Spine3": "spine_05", "L_Foot": "ball_l"}),
    ("ue4_mannequin", {"Spine2": "spine_02", "R_Collar": "clavicle_r"}),
    ("cmu_bvh", {"Spine1": "LowerBack", "L_Hip": "LeftUpLeg"}),
    ("daz_bvh", {"L_Shoulder": "lShldr"}),
])
def test_detect_other_naming_schemes(key, expect):
    preset = next(p for p in PRESETS if p.key == key)
    names = list(preset.bones.values()) + list(preset.geometry.values()) + ["root", "extra_bone"]
    if key == "ue5_manny":
        names += ["spine_02", "spine_04", "neck_02"]
    m = mp.detect(names, PRESETS)
    assert m.preset == key
    assert {j: m.bones[j] for j in expect} == expect


def test_detect_smpl_names_and_prefixes():
    m = mp.detect([f"m_avg_{n}" for n in JOINT_NAMES], PRESETS)
    assert m.preset == "smpl" and len(m.bones) == 24 and m.bones["L_Hip"] == "m_avg_L_Hip"
    m = mp.detect(["pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "spine3",
                   "neck", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow"], PRESETS)
    assert m.preset == "smplx" and m.bones["L_Knee"] == "left_knee"


def test_detect_generated_rigify_prefers_fk_controls():
    fk = next(p for p in PRESETS if p.key == "rigify")
    deform = next(p for p in PRESETS if p.key == "rigify_deform")
    names = list(fk.bones.values()) + list(fk.geometry.values()) + list(deform.bones.values()) + \
        ["torso", "tweak_spine", "upper_arm_parent.L"]
    m = mp.detect(names, PRESETS)
    assert m.preset == "rigify" and m.root == "torso" and m.bones["L_Shoulder"] == "upper_arm_fk.L"
    assert m.geometry["Pelvis"] == "ORG-spine"
    assert m.properties == {"upper_arm_parent.L": {"IK_FK": 1.0}, "torso": {"neck_follow": 1.0, "head_follow": 1.0}}


def test_no_recognisable_bones_is_one_line():
    with pytest.raises(UDEError, match="no recognisable humanoid bones") as e:
        mp.detect(["Bone", "Bone.001", "Bone.002"], PRESETS, "'Armature'")
    assert "\n" not in str(e.value)


def test_preset_round_trip_and_user_override(tmp_path):
    p = mp.Preset("My Rig!", {"Pelvis": "hip_ctrl", "L_Hip": "thigh_l"}, root="root_ctrl")
    path = mp.save_preset(tmp_path, p)
    assert path.name == "my_rig.json"
    back = mp.load_preset(path)
    assert back.bones == p.bones and back.root == "root_ctrl" and back.name == "My Rig!"
    (tmp_path / "mixamo.json").write_text(json.dumps({"name": "Mine", "bones": {"Pelvis": "X"}}))
    merged = mp.load_presets(mp.bundled_dir(), tmp_path)
    assert next(q for q in merged if q.key == "mixamo").name == "Mine"


def test_saving_never_replaces_a_preset_unasked(tmp_path):
    mp.save_preset(tmp_path, mp.Preset("Hero", {"Pelvis": "hips"}))
    with pytest.raises(UDEError, match="already exists"):
        mp.save_preset(tmp_path, mp.Preset("Hero", {"Pelvis": "other"}))
    assert mp.load_preset(tmp_path / "hero.json").bones == {"Pelvis": "hips"}
    mp.save_preset(tmp_path, mp.Preset("Hero", {"Pelvis": "other"}), overwrite=True)
    assert mp.load_preset(tmp_path / "hero.json").bones == {"Pelvis": "other"}


def test_one_broken_user_preset_does_not_hide_the_others(tmp_path):
    (tmp_path / "broken.json").write_text("{")
    problems = []
    presets = mp.load_presets(mp.bundled_dir(), tmp_path, problems=problems)
    assert any(p.key == "mixamo" for p in presets) and not any(p.key == "broken" for p in presets)
    assert len(problems) == 1 and "broken.json" in problems[0]


@pytest.mark.parametrize("text,match", [
    ("{", "not a readable JSON preset"),
    ('{"bones": {"Hips": "x"}}', "not SMPL joint names"),
    ('{"bones": {"Pelvis": 3}}', "must map names"),
    ('{"bones": {}, "properties": {"b": {"p": "x"}}}', "properties"),
])
def test_bad_presets_are_rejected(tmp_path, text, match):
    (tmp_path / "bad.json").write_text(text)
    with pytest.raises(UDEError, match=match):
        mp.load_preset(tmp_path / "bad.json")


def test_bundled_presets_cover_every_scheme():
    keys = {p.key for p in PRESETS}
    assert {"smpl", "mixamo", "rigify", "rigify_metarig", "rigify_deform", "ue4_mannequin", "ue5_manny",
            "cmu_bvh"} <= keys


# --- timeline -------------------------------------------------------------------------

def test_strip_range_follows_trim_offsets_and_fps():
    # Untrimmed strip at frame 100, 24 fps: the whole 10 s file from frame 100.
    r = timeline.strip_range("s", 100, 100, 340, 0, 0, 240, 0.0, 24.0)
    assert (r.start, r.end, r.frame) == (0.0, 10.0, 100.0)
    # Left handle moved to 124, right to 292: seconds 1..8 of the file, from frame 124.
    r = timeline.strip_range("s", 100, 124, 292, 0, 0, 240, 0.0, 24.0)
    assert (r.start, r.end, r.frame) == pytest.approx((1.0, 8.0, 124.0))
    # A sound offset of 0.5 s delays the sound inside the strip.
    r = timeline.strip_range("s", 100, 124, 292, 0, 0, 240, 0.5, 24.0)
    assert (r.start, r.end) == pytest.approx((0.5, 7.5))
    # An offset that starts the strip in silence: the file starts later on the timeline.
    r = timeline.strip_range("s", 100, 100, 340, 0, 0, 240, 2.0, 24.0)
    assert (r.start, r.frame) == pytest.approx((0.0, 148.0)) and r.end == pytest.approx(8.0)
    # NTSC rate: 29.97 fps
    r = timeline.strip_range("s", 0, 30, 60, 0, 0, 300, 0.0, 30 / 1.001)
    assert r.start == pytest.approx(1.001) and r.end == pytest.approx(2.002)
    with pytest.raises(UDEError, match="plays none"):
        timeline.strip_range("s", 100, 100, 110, 0, 0, 240, 5.0, 24.0)


@pytest.mark.parametrize("start,end,frame,fps", [(10.0, 30.0, 1, 24.0), (1.234, 3.0, 57, 30 / 1.001), (0.0, 2.0, 0, 25.0)])
def test_strip_settings_play_exactly_the_part(start, end, frame, fps):
    v = timeline.strip_settings(start, end, frame, fps)
    r = timeline.strip_range("s", v["frame_start"], v["frame_final_start"], v["frame_final_end"], 0, 0,
                             10_000, v["sound_offset"], fps)
    assert r.start == pytest.approx(start, abs=1e-9) and r.frame == frame
    assert r.end == pytest.approx(end, abs=0.5 / fps)
    # Without a sound offset (4.2) the start rounds to the nearest frame.
    v = timeline.strip_settings(start, end, frame, fps, sub_frame=False)
    assert v["sound_offset"] == 0.0
    r = timeline.strip_range("s", v["frame_start"], v["frame_final_start"], v["frame_final_end"], 0, 0,
                             10_000, 0.0, fps)
    assert r.start == pytest.approx(start, abs=0.5 / fps + 1e-9) and r.frame == frame


def test_chain_is_anchored_on_its_sound_strip():
    # text 2 s (40 frames) then audio 3 s (60 frames); the strip starts at scene frame 200, 24 fps
    segs = [[0, 40, 0], [40, 100, 1]]
    p = timeline.place_chain(segs, 20.0, 100, 24.0, [None, 200.0], 1.0)
    assert p.origin == pytest.approx(200 - 48) and p.first == 152 and p.last == 152 + 120 - 1
    assert p.segments[1] == pytest.approx((200.0, 272.0))
    assert not p.warnings
    times = p.times(24.0)
    assert times[200 - 152] == pytest.approx(2.0)  # the audio segment's first key is its first instant
    # No sound strip: start where asked
    p = timeline.place_chain([[0, 40, 0]], 20.0, 40, 30.0, [None], 10.0)
    assert (p.first, p.last) == (10, 69)
    # a second strip the chain cannot reach gets a warning
    p = timeline.place_chain([[0, 40, 1], [40, 80, 1]], 20.0, 80, 20.0, [100.0, 200.0], 1.0)
    assert p.origin == 100 and len(p.warnings) == 1 and "segment 2" in p.warnings[0]


# --- worker ---------------------------------------------------------------------------

def test_worker_reports_progress_and_result():
    def work(progress, cancelled):
        for i in range(3):
            progress("step", i / 3)
        return 42

    msgs = worker.Task(work).start().wait(5)
    assert [m.kind for m in msgs] == ["progress"] * 3 + ["done"] and msgs[-1].result == 42


def test_worker_turns_exceptions_into_one_line(capsys):
    def bad_input(progress, cancelled):
        raise UDEError("song.wav: not an audio file")

    def bug(progress, cancelled):
        raise KeyError("x\ny")

    (m,) = worker.Task(bad_input).start().wait(5)
    assert m.kind == "error" and m.error == "song.wav: not an audio file"
    (m,) = worker.Task(bug).start().wait(5)
    assert m.kind == "error" and m.error.startswith("internal error (KeyError") and "\n" not in m.error


def test_worker_cancel_stops_within_a_second():
    def slow(progress, cancelled):
        for i in range(1000):
            time.sleep(0.01)
            progress("working", i / 1000)  # raises once cancelled
        return "finished"

    job = worker.Task(slow).start()
    time.sleep(0.1)
    t = time.perf_counter()
    job.cancel()
    job.thread.join(1.0)
    assert not job.thread.is_alive() and time.perf_counter() - t < 1.0
    assert job.poll()[-1].kind == "cancelled"


def test_engine_cancelled_counts_as_cancelled():
    """The engine's own Cancelled (pipeline and diffusion sampler) ends a task as cancelled;
    another exception that only shares the class name is an error like any other."""
    pytest.importorskip("torch", reason="the diffusion sampler needs torch")
    from ude_blender.pure import engine
    from ude_core.errors import Cancelled
    from ude_core.models.diffusion import GaussianDiffusion

    assert engine.errors.Cancelled is Cancelled  # the engine the add-on found is this one

    def sampler_cancelled(progress, cancelled):  # the diffusion sampler's cancel hook, for real
        return GaussianDiffusion(4).ddim_sample(lambda x, t: x, (1, 4, 2), steps=2, cancel=lambda: True)

    (m,) = worker.Task(sampler_cancelled).start().wait(5)
    assert m.kind == "cancelled"

    def cancelled_here(progress, cancelled):
        raise Cancelled("generation cancelled")

    (m,) = worker.Task(cancelled_here).start().wait(5)
    assert m.kind == "cancelled"

    look_alike = type("Cancelled", (UDEError,), {})

    def impostor(progress, cancelled):
        raise look_alike("generation cancelled")

    (m,) = worker.Task(impostor).start().wait(5)
    assert m.kind == "error" and m.error == "generation cancelled"
    assert engine.is_cancelled_error(Cancelled("x")) and not engine.is_cancelled_error(look_alike("x"))


class FakeTask:
    """What `drain` reads of a Task: its queued messages."""

    def __init__(self, *messages):
        self.messages = list(messages)

    def poll(self):
        out, self.messages = self.messages, []
        return out


def drain_calls(task, interval=0.1):
    calls = []
    nxt = worker.drain(task, lambda stage, f: calls.append(("progress", stage, f)),
                       lambda result: calls.append(("done", result)), lambda line: calls.append(("error", line)),
                       lambda: calls.append(("cancelled",)), interval)
    return nxt, calls


def test_drain_dispatches_until_the_final_message():
    M = worker.Message
    assert drain_calls(None) == (None, [])  # no task: the timer ends
    assert drain_calls(FakeTask(), 0.25) == (0.25, [])  # nothing yet: ask again later
    task = FakeTask(M("progress", "a", 0.1), M("progress", "b", 0.5))
    assert drain_calls(task) == (0.1, [("progress", "a", 0.1), ("progress", "b", 0.5)])
    assert drain_calls(FakeTask(M("progress", "a", 0.9), M("done", result=7))) == \
        (None, [("progress", "a", 0.9), ("done", 7)])
    assert drain_calls(FakeTask(M("error", error="bad file"))) == (None, [("error", "bad file")])
    assert drain_calls(FakeTask(M("cancelled"))) == (None, [("cancelled",)])


def test_drain_reads_a_real_task_to_its_end():
    def work(progress, cancelled):
        progress("half", 0.5)
        return "ok"

    task = worker.Task(work).start()
    task.thread.join(5)
    assert drain_calls(task) == (None, [("progress", "half", 0.5), ("done", "ok")])


def test_stand_in_body_is_closed_and_bound():
    heads, tails = smpl_rig.bone_layout()
    body = smpl_rig.stand_in_body(heads, tails)
    assert len(body.vertices) == len(body.joint) and set(body.joint.tolist()) == set(range(24))
    edges = {}
    for f in body.faces:
        for a, b in zip(f, f[1:] + f[:1]):
            edges[frozenset((a, b))] = edges.get(frozenset((a, b)), 0) + 1
    assert set(edges.values()) == {2}  # every edge shared by two faces: closed parts
    assert heads[15, 2] > 1.4 and abs(heads[:, 1].max()) < 0.2  # standing, facing -Y, Z up
