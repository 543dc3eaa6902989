"""The held-out prompt set and its measures, on synthetic joints (no data, no model)."""

import numpy as np
import pytest

from ude_core.motion.skeleton import JOINT_NAMES, joints_from_poses, pelvis_height
from ude_research.eval import prompt_set as ps
from ude_research.eval.follow_check import select_prompts, speed_order, summarise

FPS = 20.0
T = 80  # 4 s
t = np.arange(T) / FPS
L_SH, R_SH, L_HIP, SPINE1 = 16, 17, 1, 3


def _poses(arms_down: bool = True) -> np.ndarray:
    """(T, 24, 3) axis-angle poses of a person standing with the arms down."""
    p = np.zeros((T, 24, 3))
    if arms_down:
        p[:, L_SH, 2] = np.radians(-80)  # the left arm points +X at rest: about +Z down
        p[:, R_SH, 2] = np.radians(80)
    return p


def _trans(x=None, y=None, z=None) -> np.ndarray:
    tr = np.zeros((T, 3))
    tr[:, 1] = pelvis_height()
    for i, v in enumerate((x, y, z)):
        if v is not None:
            tr[:, i] += v
    return tr


def _joints(poses=None, trans=None) -> np.ndarray:
    return joints_from_poses(_poses() if poses is None else poses, _trans() if trans is None else trans)


def _still():
    return _joints()


def _walk(speed):
    return lambda: _joints(trans=_trans(z=speed * t))


def _turn(deg):
    p = _poses()
    yaw = np.radians(deg) * np.clip(t / t[-1] * 1.2, 0, 1)  # turns about +Y, then holds
    p[:, 0, 1] = yaw
    # walks 0.8 m/s along its facing: R_y(yaw) takes +Z to (sin yaw, 0, cos yaw)
    x, z = np.cumsum(0.8 * np.sin(yaw)) / FPS, np.cumsum(0.8 * np.cos(yaw)) / FPS
    return _joints(p, _trans(x=x - x[0], z=z - z[0]))


def _bow():
    p = _poses()
    p[:, SPINE1, 0] = np.radians(60) * np.sin(np.pi * t / t[-1])  # about +X: the chest goes to +Z
    return _joints(p)


def _kick():
    p = _poses()
    p[:, L_HIP, 0] = np.radians(-90) * np.sin(np.pi * t / t[-1])  # the left leg swings forward
    return _joints(p)


def _arms(left: bool, right: bool, wave: bool):
    p = _poses()
    osc = np.radians(20) * np.sin(2 * np.pi * 2 * t) if wave else 0.0
    if left:
        p[:, L_SH, 2] = np.radians(70) + osc
    if right:
        p[:, R_SH, 2] = -np.radians(70) - osc
    return lambda: _joints(p)


def _punch():
    p = _poses()
    p[:, R_SH] = 0.0
    p[:, R_SH, 1] = np.radians(90) * np.clip(np.sin(2 * np.pi * t), 0, 1)  # -X swings to +Z
    return _joints(p)


def _hop() -> np.ndarray:
    """Pelvis lift (T,) of one 0.3 m hop from 1.0 s to 1.6 s."""
    return 0.3 * np.clip(np.sin(np.pi * (t - 1.0) / 0.6), 0, None) * (t > 1.0) * (t < 1.6)


def _jump():
    return _joints(trans=_trans(y=_hop()))


def _crouch():
    return _joints(trans=_trans(y=-0.4 * np.sin(np.pi * t / t[-1])))


def _dance():
    p = _poses()
    w = 2 * np.pi * 1.5 * t
    p[:, L_SH, 2] = np.radians(-20) + np.radians(70) * np.sin(w)
    p[:, R_SH, 2] = np.radians(20) + np.radians(70) * np.sin(w + 1)
    p[:, SPINE1, 2] = np.radians(20) * np.sin(w / 2)
    p[:, L_HIP, 0] = np.radians(-30) * np.clip(np.sin(w), 0, 1)
    return _joints(p, _trans(x=0.3 * np.sin(w / 3)))


DOES = {
    "walk": _walk(1.2), "stroll": _walk(0.6), "jog": _walk(2.3), "run": _walk(3.5), "sprint": _walk(4.5),
    "walk_backwards": _walk(-0.5), "turn_left": lambda: _turn(90), "turn_right": lambda: _turn(-90),
    "bow": _bow, "kick": _kick,
    "wave_left": _arms(True, False, True), "wave_right": _arms(False, True, True),
    "wave_both": _arms(True, True, True), "raise_left": _arms(True, False, False),
    "raise_right": _arms(False, True, False), "raise_both": _arms(True, True, False),
    "punch": _punch, "jump": _jump, "crouch": _crouch, "dance": _dance,
}


def test_counts_and_no_duplicates():
    assert len(ps.PROMPTS) >= 17
    assert sum(len(v) for v in ps.PROMPTS.values()) >= 220
    assert min(len(v) for v in ps.PROMPTS.values()) >= 10
    every = [p for v in ps.PROMPTS.values() for p in v]
    assert len(every) == len(set(every))
    assert len({" ".join(p.lower().split()) for p in every}) == len(every)
    assert all(p.strip() == p and p for p in every)
    assert set(ps.PROMPTS) == set(ps.MEASURES) == set(ps.EVALUATOR_KIND) == set(ps.UNITS) == set(DOES)
    assert set(ps.SPEED_ORDER) <= set(ps.PROMPTS)


def test_the_dev_set_covers_every_kind_in_other_words():
    from ude_research.eval.dev_prompts import DEV_PROMPTS

    assert set(DEV_PROMPTS) == set(ps.PROMPTS)
    assert min(len(v) for v in DEV_PROMPTS.values()) >= 5
    norm = lambda p: " ".join(p.lower().split())  # noqa: E731
    dev = [norm(p) for v in DEV_PROMPTS.values() for p in v]
    held_out = {norm(p) for v in ps.PROMPTS.values() for p in v}
    assert len(dev) == len(set(dev)) and not set(dev) & held_out
    assert select_prompts(["bow"], 2, DEV_PROMPTS) == {"bow": DEV_PROMPTS["bow"][:2]}


def test_joint_indices_match_the_skeleton():
    for name, idx in (("Pelvis", ps.PELVIS), ("L_Hip", ps.L_HIP), ("R_Hip", ps.R_HIP), ("Head", ps.HEAD),
                      ("L_Ankle", ps.L_ANKLE), ("R_Ankle", ps.R_ANKLE), ("L_Foot", ps.L_FOOT),
                      ("R_Foot", ps.R_FOOT), ("L_Shoulder", ps.L_SHOULDER), ("R_Shoulder", ps.R_SHOULDER),
                      ("L_Wrist", ps.L_WRIST), ("R_Wrist", ps.R_WRIST)):
        assert JOINT_NAMES[idx] == name


def test_plus_x_is_the_bodys_left_and_the_rest_pose_faces_plus_z():
    j = _joints(_poses(arms_down=False))
    assert j[0, ps.L_WRIST, 0] > j[0, ps.PELVIS, 0] > j[0, ps.R_WRIST, 0]
    np.testing.assert_allclose(ps.facing(j[:1])[0], [0.0, 1.0], atol=0.05)


@pytest.mark.parametrize("kind", sorted(DOES))
def test_measure_passes_on_the_motion_and_fails_standing_still(kind):
    ok, value = ps.MEASURES[kind](DOES[kind](), FPS)
    assert ok, (kind, value)
    ok, value = ps.MEASURES[kind](_still(), FPS)
    assert not ok, (kind, value)


@pytest.mark.parametrize("kind", sorted(DOES))
def test_measures_do_not_depend_on_where_the_clip_starts_or_faces(kind):
    j = DOES[kind]()
    a = np.radians(130)
    turn = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    moved = j @ turn.T + np.array([3.0, 0.0, -2.0])
    assert ps.MEASURES[kind](moved, FPS)[1] == pytest.approx(ps.MEASURES[kind](j, FPS)[1], abs=1e-6)


def test_left_turn_is_positive_heading():
    j = _turn(90)
    assert ps.heading_change_deg(j, FPS) == pytest.approx(90, abs=3)
    assert ps.MEASURES["turn_left"](j, FPS)[0] and not ps.MEASURES["turn_right"](j, FPS)[0]
    # the body's left at the start is +X: after a left turn the walk bends towards +X
    assert j[-1, ps.PELVIS, 0] > 0.3
    r = _turn(-90)
    assert ps.MEASURES["turn_right"](r, FPS)[0] and not ps.MEASURES["turn_left"](r, FPS)[0]
    assert not ps.MEASURES["turn_left"](_turn(30), FPS)[0]


def test_the_other_hand_does_not_count():
    left, right, both = _arms(True, False, True)(), _arms(False, True, True)(), _arms(True, True, True)()
    assert not ps.MEASURES["wave_left"](right, FPS)[0] and not ps.MEASURES["raise_right"](left, FPS)[0]
    assert not ps.MEASURES["wave_both"](left, FPS)[0] and not ps.MEASURES["raise_both"](right, FPS)[0]
    assert ps.MEASURES["wave_left"](both, FPS)[0] and ps.MEASURES["wave_right"](both, FPS)[0]


def test_speed_bands_and_travel_limits():
    assert not ps.MEASURES["walk"](_walk(2.3)(), FPS)[0]  # a jog is no walk
    assert not ps.MEASURES["stroll"](_walk(1.5)(), FPS)[0]
    assert not ps.MEASURES["sprint"](_walk(2.3)(), FPS)[0]
    assert not ps.MEASURES["walk_backwards"](_walk(1.0)(), FPS)[0]
    bow_walking = _bow() + np.array([0.0, 0.0, 1.0]) * t[:, None, None]  # bows while walking 4 m
    assert not ps.MEASURES["bow"](bow_walking, FPS)[0]
    dance_walking = _dance() + np.array([0.0, 0.0, 1.2]) * t[:, None, None]  # 4.8 m in 4 s
    assert not ps.MEASURES["dance"](dance_walking, FPS)[0]


def test_speed_order_share():
    assert ps.speed_order_share({"stroll": [0.5, 0.6], "walk": [1.0, 1.1], "run": [3.0]}) == 1.0
    assert ps.speed_order_share({"stroll": [2.0], "walk": [1.0]}) == 0.0
    # stroll 1.0 vs walk (0.9, 1.0, 1.5): one loss, one tie (half), one win
    assert ps.speed_order_share({"stroll": [1.0], "walk": [0.9, 1.0, 1.5]}) == pytest.approx(0.5)
    assert np.isnan(ps.speed_order_share({"walk": [1.0]}))
    # kinds follow SPEED_ORDER, not the dict's order; a custom order flips the answer
    speeds = {"sprint": [5.0], "stroll": [0.5]}
    assert ps.speed_order_share(speeds) == 1.0
    assert ps.speed_order_share(speeds, ("sprint", "stroll")) == 0.0


def test_real_kind_matching():
    assert ps.real_kind_matches("sprint", "dash") and not ps.real_kind_matches("sprint", "run")
    assert not ps.real_kind_matches("wave_left", "bye")  # bye does not say which hand
    assert ps.real_kind_matches("jump", None, "Jump, hop on one foot")
    assert not ps.real_kind_matches("crouch", None, "walk")
    assert ps.real_kind_matches("walk", "walk", style="normal") and ps.real_kind_matches("walk", "walk")
    assert ps.real_kind_matches("stroll", "walk", style="elderly")
    assert not ps.real_kind_matches("stroll", "walk", style="normal")
    for kind, labels in ps.EVALUATOR_KIND.items():
        assert labels is None or set(ps.REAL_CONTENT.get(kind, ())) <= set(labels), kind


def test_follow_check_summaries():
    assert select_prompts(["bow", "kick"], 3) == {"bow": ps.PROMPTS["bow"][:3], "kick": ps.PROMPTS["kick"][:3]}
    rows = [{"kind": "walk", "passed": True, "value": 1.0, "speed": 1.0, "read_ok": True},
            {"kind": "walk", "passed": False, "value": 2.0, "speed": 2.0, "read_ok": False},
            {"kind": "jump", "passed": True, "value": 0.2, "speed": 0.0, "read_ok": None},
            {"kind": "run", "passed": True, "value": 3.0, "speed": 3.0, "read_ok": True}]
    s = summarise(rows, ["walk", "jump", "run", "bow"])
    assert s["walk"]["pass"] == 0.5 and s["walk"]["median"] == 1.5 and s["jump"]["read_back"] is None
    assert "bow" not in s
    assert speed_order(rows)["all_pairs"] == 1.0 and speed_order(rows)["walk<run"] == 1.0


def test_real_rows_measure_the_test_clips_of_each_kind(tmp_path):
    from ude_core.conditions.audio import AUDIO_DIM
    from ude_core.motion.features import encode
    from ude_core.motion.motion import Motion
    from ude_research.data.dataset import AUDIO_PER_FRAME, Clip, MotionDataset
    from ude_research.eval.follow_check import real_rows, score

    walk = Motion(FPS, _trans(z=1.2 * t), _poses())
    hop = Motion(FPS, _trans(y=_hop()), _poses())
    feats = [encode(m, "rot6d") for m in (walk, hop, walk, walk)]
    clips = [Clip("w", "bandai", "test", ["x"], 0, T, tags={"content": "walk"}),
             Clip("j", "cmu", "test", ["y"], T, T, tags={"description": "Jump up and down"}),
             Clip("w_train", "bandai", "train", ["x"], 2 * T, T, tags={"content": "walk"}),
             # a music pair keeps its clip's tags but is time-warped: not real motion
             Clip("w_music0", "bandai", "test", ["x"], 3 * T, T, audio_start=0, tags={"content": "walk"})]
    audio = np.zeros((T * AUDIO_PER_FRAME, AUDIO_DIM), np.float32)
    ds = MotionDataset.save(tmp_path, clips, np.concatenate(feats), audio)
    rows = real_rows(ds, ["walk", "jump", "bow"])
    assert sorted((r["kind"], r["prompt"]) for r in rows) == [("jump", "j"), ("walk", "w")]
    score(rows)
    assert all(r["passed"] for r in rows), [(r["kind"], r["value"]) for r in rows]
