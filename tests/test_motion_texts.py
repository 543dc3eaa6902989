"""Descriptions computed from a clip's own motion (ude_research.data.motion_texts), on
synthetic motions: a rest-pose body whose root slides, turns, rises or sinks, and whose
limbs are posed by hand, so no data archive is needed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ude_core.motion.motion import Motion, swap_left_right
from ude_core.motion.skeleton import pelvis_height
from ude_research.data import motion_texts as mt

FPS = 20.0
PELVIS, L_HIP, R_HIP, R_SHOULDER, L_WRIST = 0, 1, 2, 17, 20


def body(seconds=4.0, velocity=(0.0, 0.0, 0.0), yaw_deg=0.0, lift=None, poses=None, walk=0.0) -> Motion:
    """The rest pose (T-pose) standing on the floor, its root moving at `velocity` (m/s,
    world axes) and turning by `yaw_deg` in total about +Y at a steady rate, plus `walk`
    m/s along its own (turning) facing; `lift(t)` adds a height; `poses(t, p)` may pose
    joints (axis-angle, p is (T, 24, 3))."""
    n = int(seconds * FPS)
    t = np.arange(n) / FPS
    yaw = np.radians(yaw_deg) * t / max(t[-1], 1e-9)
    trans = np.zeros((n, 3))
    trans[:, 1] = pelvis_height()
    trans += t[:, None] * np.asarray(velocity, float)
    # facing (sin yaw, 0, cos yaw): a positive yaw about +Y carries +Z towards +X
    trans[1:, 0] += np.cumsum(walk / FPS * np.sin(yaw[:-1]))
    trans[1:, 2] += np.cumsum(walk / FPS * np.cos(yaw[:-1]))
    if lift is not None:
        trans[:, 1] += lift(t)
    p = np.zeros((n, 24, 3))
    p[:, 0, 1] = yaw
    if poses is not None:
        poses(t, p)
    return Motion(FPS, trans, p)


def texts(m, seed=0, n=4):
    out = mt.describe_motion(m, np.random.default_rng(seed), n)
    assert 1 <= len(out) <= n and len(set(out)) == len(out)
    return out


def all_texts(m, seeds=range(6)):
    return [t for s in seeds for t in texts(m, s)]


def has_any(text, words):
    return any(w in text for w in words)


def test_left_is_plus_x_and_a_counter_clockwise_yaw_turns_left():
    # the conventions the module relies on: at rest the left wrist is at +X of the pelvis...
    j = body(1.0).joints()
    assert j[0, L_WRIST, 0] - j[0, PELVIS, 0] > 0.5
    # ...and a positive rotation about +Y (counter-clockwise seen from above) turns the
    # facing (+Z) towards +X, i.e. to the body's left
    j = body(1.0, yaw_deg=90).joints()
    across = j[-1, L_HIP] - j[-1, R_HIP]
    facing = np.cross(across, [0, 1, 0])
    assert facing[0] > 0.9 * np.linalg.norm(facing)


def test_walk_forward():
    m = body(4.0, (0, 0, 1.2))
    f = mt.motion_facts(m)
    assert f.speed == pytest.approx(1.2, abs=0.05) and f.forward == pytest.approx(4.74, abs=0.1)
    assert abs(f.sideways) < 0.01 and abs(f.turn) < 1 and f.seconds == pytest.approx(4.0)
    for t in all_texts(m):
        assert has_any(t, ("walk", "step")) and has_any(t, ("forward", "ahead")), t
        assert not has_any(t, ("back", "left", "right", "run", "jog", "slow", "turn")), t


def test_speed_classes():
    for v, words, not_words in ((0.5, ("slow",), ("run", "jog")),
                                (2.0, ("jog", "gentle pace", "easy pace"), ("walk", "slow")),
                                (3.0, ("run",), ("walk", "jog", "slow", "gentle")),
                                (5.0, ("sprint", "very fast", "dash"), ("walk", "jog", "slow"))):
        for t in all_texts(body(4.0, (0, 0, v))):
            assert has_any(t, words) and not has_any(t, not_words), (v, t)


def test_backwards_and_sideways():
    f = mt.motion_facts(body(4.0, (0, 0, -1.2)))
    assert f.forward < -4 and f.path_forward < -4
    for t in all_texts(body(4.0, (0, 0, -1.2))):
        assert has_any(t, ("backward", "backwards", "in reverse")) and "forward" not in t, t
    # +X is the body's left
    f = mt.motion_facts(body(4.0, (1.0, 0, 0)))
    assert f.sideways > 3.5 and abs(f.forward) < 0.01
    for t in all_texts(body(4.0, (1.0, 0, 0))):
        assert "left" in t and "right" not in t and "forward" not in t, t
    for t in all_texts(body(4.0, (0.7, 0, 0.7))):
        assert "left" in t and has_any(t, ("forward", "diagonally")), t


def test_turns():
    walk_left = body(4.0, yaw_deg=90, walk=1.0)  # a quarter circle, counter-clockwise from above
    f = mt.motion_facts(walk_left)
    assert f.turn == pytest.approx(90, abs=8)
    assert f.sideways > 1.5 and f.forward > 1.5 and f.path_forward > 3.5 and abs(f.path_sideways) < 0.3
    seen = all_texts(walk_left, range(20))
    assert all("right" not in t for t in seen)
    assert any("left" in t and "turn" in t for t in seen)
    assert mt.motion_facts(body(4.0, yaw_deg=-90)).turn == pytest.approx(-90, abs=8)
    around = all_texts(body(4.0, yaw_deg=180), range(20))
    assert any("turn" in t and "around" in t or "other way" in t for t in around)
    # a spin keeps counting past 180 degrees (the ends are averaged over END_S, which
    # clips a turn still going on at both ends by about its rate x END_S)
    assert mt.motion_facts(body(4.0, yaw_deg=400)).turn == pytest.approx(400, rel=0.1)
    assert any(has_any(t, ("all the way around", "full circle", "spins")) for t in all_texts(body(4.0, yaw_deg=400)))


def test_still_body():
    m = body(3.0)
    f = mt.motion_facts(m)
    assert f.speed < 0.01 and f.travel < 0.01 and f.crouch < 0.01 and f.jump == 0
    assert max(f.arm_activity) < 0.01 and f.leg_activity < 0.01 and abs(f.lean) < 0.5
    for t in all_texts(m):
        assert has_any(t, ("still", "in place", "barely", "where they are", "one spot")), t
        assert not has_any(t, ("walk", "run", "left", "right", "turn", "jump")), t


def raise_right_arm(t, p):
    p[:, R_SHOULDER] = (0, 0, -np.pi / 2)  # the right arm (along -X at rest) points up


def wave_right_arm(t, p):
    p[:, R_SHOULDER] = np.stack([0 * t, 0 * t, 0.6 * np.sin(2 * np.pi * 1.5 * t)], 1)


def kick_left_leg(t, p):
    p[:, L_HIP] = np.stack([-np.pi / 2 * (np.sin(2 * np.pi * 0.5 * t) > 0), 0 * t, 0 * t], 1)


def test_limbs_and_body():
    f = mt.motion_facts(body(2.0, poses=raise_right_arm))
    assert f.hand_raise[1] > 0.3 and f.hand_raise[0] < 0
    seen = all_texts(body(2.0, poses=raise_right_arm))
    assert all("left" not in t for t in seen) and any("right hand" in t or "right arm" in t for t in seen)

    f = mt.motion_facts(body(3.0, poses=wave_right_arm))
    assert f.arm_activity[1] > 1.0 and f.arm_activity[0] < 0.01
    seen = all_texts(body(3.0, poses=wave_right_arm))
    assert all("left" not in t for t in seen) and any("right" in t for t in seen)

    f = mt.motion_facts(body(4.0, poses=kick_left_leg))
    assert f.kick[0] > 0.6 and f.kick[1] < 0.01
    assert any("left leg" in t for t in all_texts(body(4.0, poses=kick_left_leg)))

    hop = body(3.0, lift=lambda t: 0.35 * np.clip(np.sin(np.pi * (t - 1.2) / 0.5), 0, None) * ((t > 1.2) & (t < 1.7)))
    assert mt.motion_facts(hop).jump > 0.25
    assert any(has_any(t, ("jump", "leap")) for t in all_texts(hop))

    # the pelvis sinks 0.4 m for a second (standing height stays the median)
    squat = body(3.0, lift=lambda t: -0.4 * np.clip(np.sin(np.pi * (t - 1.0)), 0, None) * ((t > 1) & (t < 2)))
    assert mt.motion_facts(squat).crouch > 0.35 and mt.motion_facts(squat).jump == 0
    assert any(has_any(t, ("crouch", "squat")) for t in all_texts(squat))

    def bow(t, p):
        p[:, 3] = np.stack([0.9 * np.sin(np.pi * t / t[-1]), 0 * t, 0 * t], 1)  # spine1 tips forward

    f = mt.motion_facts(body(3.0, poses=bow))
    assert f.head_drop > 0.15 and f.lean > 10
    assert any(has_any(t, ("bow", "bend")) for t in all_texts(body(3.0, poses=bow)))


def test_duration_words():
    seen = " ".join(all_texts(body(5.0, (0, 0, 1.2)), range(30)))
    assert "five seconds" in seen and "three seconds" not in seen
    assert "a moment" in " ".join(all_texts(body(1.0), range(30)))


def test_mirror_swaps_sides():
    def pose(t, p):
        raise_right_arm(t, p)
        kick_left_leg(t, p)

    m = body(4.0, (-0.6, 0, 0.8), yaw_deg=-70, poses=pose)
    f, g = mt.motion_facts(m), mt.motion_facts(m.mirror())
    assert g.hand_raise == f.hand_raise[::-1] and g.kick == f.kick[::-1] and g.arm_activity == f.arm_activity[::-1]
    assert g.turn == -f.turn and g.sideways == -f.sideways and g.path_sideways == -f.path_sideways
    assert f.turn < -45 and f.sideways < 0
    same = {k: v for k, v in dataclasses.asdict(f).items()
            if k not in ("hand_raise", "kick", "arm_activity", "turn", "sideways", "path_sideways")}
    assert same == {k: dataclasses.asdict(g)[k] for k in same}
    for seed in range(10):
        a = texts(m, seed)
        assert texts(m.mirror(), seed) == [swap_left_right(t) for t in a]
    assert any("right" in t for seed in range(10) for t in texts(m, seed))


def test_deterministic_varied_and_never_held_out_phrasing():
    m = body(4.0, yaw_deg=90, walk=1.2)
    assert texts(m, 3) == texts(m, 3)
    seen = set(all_texts(m, range(40)))
    assert len(seen) > 20
    assert len({t.split()[1] for t in seen if t.startswith(("a ", "an "))}) >= 4  # several subjects
    for t in seen:
        assert not t.startswith(mt.BANNED_STARTS) and t == t.strip() and "  " not in t, t
    assert len(mt.describe_motion(m, np.random.default_rng(0), n=1)) == 1
    # a single frame is described, not an error
    assert texts(Motion(FPS, np.zeros((1, 3)), np.zeros((1, 24, 3))))
