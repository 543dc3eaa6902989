"""Planted feet: foot locking, two-bone IK and grounding (ude_core.post.cleanup), its switch,
and the foot metrics."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from test_contacts import walk_motion
from ude_research.eval import metrics
from ude_core.post.cleanup import CleanupConfig, clean_motion, plant_feet, two_bone_ik
from ude_core.motion.contacts import CONTACT_JOINTS, ground_level, spans
from ude_core.inference.job import Options, parse_job_text
from ude_core.motion.motion import Motion

LEG_JOINTS = (1, 2, 4, 5, 7, 8, 10, 11)
UPPER = [j for j in range(24) if j not in LEG_JOINTS and j != 0]


def span_spread(motion, contacts) -> float:
    """Largest movement (m) of a contact joint within one of its contact spans."""
    feet = motion.joints().astype(np.float64)[:, CONTACT_JOINTS]
    worst = 0.0
    for k in range(4):
        for s, e in spans(contacts[:, k]):
            worst = max(worst, float(np.ptp(feet[s:e, k], axis=0).max()))
    return worst


@pytest.mark.parametrize("fps", [20.0, 30.0])
def test_locked_feet_hold_within_a_millimetre(fps):
    raw, _ = walk_motion(fps, slide=0.15)
    clean = clean_motion(raw)
    assert clean.contacts.sum(axis=0).min() > 0.3 * raw.num_frames  # every joint gets planted
    assert span_spread(raw, clean.contacts) > 0.05  # the raw feet slide several cm
    assert span_spread(clean, clean.contacts) < 1e-3


def test_a_body_gliding_for_seconds_keeps_its_travel():
    # a generated walk-back that slides the whole body back over dragging feet: the feet are
    # planted anew as they drag (ContactConfig.max_drift) rather than holding the body in place
    fps = 20.0
    t = np.arange(200) / fps
    trans = np.zeros((len(t), 3))
    trans[:, 2] = -0.2 * t
    raw = Motion(fps, trans, np.zeros((len(t), 24, 3)))
    clean = clean_motion(raw)
    travel = lambda m: float(np.linalg.norm(m.trans[-1, [0, 2]] - m.trans[0, [0, 2]]))  # noqa: E731
    assert travel(raw) == pytest.approx(1.99, abs=0.01)
    assert travel(clean) > 0.8 * travel(raw)
    assert len(spans(clean.contacts[:, 0])) >= 4
    assert span_spread(clean, clean.contacts) < 1e-3  # and each plant holds


def test_two_bone_ik_keeps_bone_lengths_and_reaches():
    rng = np.random.default_rng(1)
    n = 500
    hip = rng.normal(0, 0.1, (n, 3))
    knee = hip + np.array([0, -0.39, 0]) + rng.normal(0, 0.08, (n, 3))
    ankle = knee + np.array([0, -0.42, -0.05]) + rng.normal(0, 0.08, (n, 3))
    l1, l2 = np.linalg.norm(knee - hip, axis=1), np.linalg.norm(ankle - knee, axis=1)
    target = hip + (ankle - hip) * rng.uniform(0.6, 0.97, (n, 1)) + rng.normal(0, 0.05, (n, 3))
    hinge = np.tile([1.0, 0, 0], (n, 1))
    q1, q2 = two_bone_ik(hip, knee, ankle, target, hinge)
    new_knee = hip + np.einsum("nij,nj->ni", q1, knee - hip)
    new_ankle = new_knee + np.einsum("nij,nj->ni", q2 @ q1, ankle - knee)
    assert np.allclose(np.linalg.norm(new_knee - hip, axis=1), l1, atol=1e-9)
    assert np.allclose(np.linalg.norm(new_ankle - new_knee, axis=1), l2, atol=1e-9)
    reachable = np.linalg.norm(target - hip, axis=1) < 0.98 * (l1 + l2)
    assert reachable.mean() > 0.8
    assert np.abs(new_ankle - target)[reachable].max() < 1e-6
    # the knee keeps bending the way it bent
    old_n = np.cross(knee - hip, ankle - knee)
    new_n = np.cross(new_knee - hip, new_ankle - new_knee)
    bent = np.linalg.norm(old_n, axis=1) > 0.02
    assert (np.sum(old_n * new_n, axis=1)[bent] > 0).all()
    # rotations are rotations
    for q in (q1, q2):
        assert np.allclose(q @ np.swapaxes(q, 1, 2), np.eye(3), atol=1e-9)
        assert np.allclose(np.linalg.det(q), 1.0)


def test_bone_lengths_hold_in_the_cleaned_motion():
    clean = clean_motion(walk_motion(20.0, slide=0.25)[0])
    j = clean.joints().astype(np.float64)
    for a, b in ((1, 4), (4, 7), (7, 10), (2, 5), (5, 8), (8, 11)):
        length = np.linalg.norm(j[:, b] - j[:, a], axis=1)
        assert np.ptp(length) < 1e-5


def test_no_popping():
    raw, _ = walk_motion(20.0, slide=0.1)
    clean = clean_motion(raw)
    step = lambda m, k: np.linalg.norm(np.diff(m.joints()[:, k], axis=0), axis=-1).max()  # noqa: E731
    for knee in (4, 5):
        assert step(clean, knee) < 1.5 * step(raw, knee) + 0.01
    # and the legs' rotations change smoothly: no frame-to-frame jump beyond the raw's
    jump = lambda m: np.abs(np.diff(m.poses[:, LEG_JOINTS], axis=0)).max()  # noqa: E731
    assert jump(clean) < 2 * jump(raw) + 0.05


def test_frames_away_from_contacts_are_untouched():
    raw, _ = walk_motion(20.0, slide=0.1)
    cfg = CleanupConfig(ground=False, blend=0.1, clearance=0.0)  # the locks alone (the swing: below)
    poses, trans, contacts = plant_feet(raw.poses, raw.trans, raw.fps, config=cfg)
    blend = int(round(cfg.blend * raw.fps))
    near = np.zeros(raw.num_frames, bool)
    for s, e in spans(contacts.any(axis=1)):
        near[max(0, s - blend):e + blend] = True
    # the walk always has a foot down; free the left leg's frames in the right leg's swing
    left_free = np.ones(raw.num_frames, bool)
    for k in (0, 1):
        for s, e in spans(contacts[:, k]):
            left_free[max(0, s - blend - 1):e + blend + 1] = False
    assert left_free.sum() > 5
    # the free foot goes where it went, moved over the floor only as the pelvis was (where
    # the pelvis is lowered for the other leg, the free knee bends to keep the foot's height)
    before, after = raw.joints().astype(np.float64), Motion(20.0, trans, poses).joints().astype(np.float64)
    over_floor = (trans - raw.trans) * [1.0, 0.0, 1.0]
    moved = after[:, [7, 10]] - before[:, [7, 10]] - over_floor[:, None]
    assert np.abs(moved[left_free]).max() < 1e-4
    assert np.array_equal(poses[:, UPPER], raw.poses[:, UPPER])  # the upper body is never rotated


def test_other_joints_change_little():
    raw, _ = walk_motion(20.0, slide=0.1)
    clean = clean_motion(raw)
    d = clean.joints()[:, UPPER] - raw.joints()[:, UPPER]
    d -= d.mean(axis=(0, 1))  # the clip's one floor shift
    assert np.linalg.norm(d, axis=-1).mean() < 0.02


@pytest.mark.parametrize("lift", [0.06, -0.04])
def test_grounding_removes_float_and_sinking(lift):
    raw, _ = walk_motion(20.0)
    raw.trans[:, 1] += lift
    clean = clean_motion(raw)
    ground = ground_level(clean.joints())
    planted = clean.contacts.any(axis=1)
    assert np.abs(ground[planted]).max() < 0.01
    assert ground.min() > -0.003
    before = metrics.foot_metrics(raw.joints(), 20.0, clean.contacts)
    after = metrics.foot_metrics(clean.joints(), 20.0, clean.contacts)
    if lift > 0:  # a planted foot may keep up to CleanupConfig.touch (1 cm) of its own height
        assert before["float"] > 0.04 and after["float"] < CleanupConfig().touch
    else:
        assert before["penetration"] > 0.02 and after["penetration"] < 0.001


def test_foot_metrics_measure_a_known_slide():
    raw, _ = walk_motion(20.0, slide=0.3)
    clean = clean_motion(raw)
    m = metrics.foot_metrics(raw.joints(), 20.0, clean.contacts)
    assert 0.2 < m["skate"] < 0.45 and m["skate_share"] > 0.9
    c = metrics.foot_metrics(clean.joints(), 20.0, clean.contacts)
    assert c["skate"] < 0.005 and c["skate_share"] < 0.05
    detected = metrics.foot_metrics(raw.joints(), 20.0)  # contacts found by the metric itself
    assert detected["contact_share"] > 0.3


def test_switch_in_options_job_files_and_cli():
    assert Options().cleanup is True
    assert Options(cleanup=False).validate().cleanup is False
    from ude_core.errors import UDEError

    with pytest.raises(UDEError, match="cleanup"):
        Options(cleanup="no").validate()
    job = parse_job_text('cleanup = false\n[[segments]]\nkind = "text"\nprompt = "walk"\nseconds = 2\n',
                         base=__import__("pathlib").Path("."))
    assert job[0].options.cleanup is False
    with pytest.raises(UDEError, match="cleanup"):
        parse_job_text('cleanup = 1\n[[segments]]\nkind = "text"\nprompt = "walk"\nseconds = 2\n',
                       base=__import__("pathlib").Path("."))
    from ude_core.cli import add_generate_arguments, options_from_args

    parser = argparse.ArgumentParser()
    add_generate_arguments(parser)
    assert options_from_args(parser.parse_args(["--text", "x"])).cleanup is True
    assert options_from_args(parser.parse_args(["--text", "x", "--no-cleanup"])).cleanup is False
    # a job file's choice stands unless the command line says otherwise
    assert options_from_args(parser.parse_args(["--text", "x"]), Options(cleanup=False)).cleanup is False


def test_pipeline_applies_the_switch(tmp_path):
    from ude_core.models.bundle import init_bundle
    from ude_core.models.config import default_config
    from ude_core.inference.job import Segment
    from ude_core.inference.pipeline import UDEPipeline

    init_bundle(tmp_path / "ude", default_config(), seed=0)
    pipe = UDEPipeline.load(tmp_path / "ude")
    seg = [Segment("text", prompt="a person walks", seconds=2.0)]
    (off,) = pipe.generate(seg, Options(seed=3, cleanup=False))
    (on,) = pipe.generate(seg, Options(seed=3))
    assert off.contacts is None and on.contacts is not None
    expected = clean_motion(off)
    assert np.allclose(on.poses, expected.poses) and np.allclose(on.trans, expected.trans)
    assert (on.contacts == expected.contacts).all()


def test_a_shuffling_swing_is_lifted_and_a_high_step_left_alone():
    from ude_core.post.cleanup import swing_clearance

    down = np.zeros(40, bool)
    down[:10] = down[30:] = True  # a 1 s swing at 20 fps... too long for a step's swing
    toe = np.zeros((40, 3))
    toe[:, 2] = np.linspace(0, 1.2, 40)
    assert not swing_clearance(down, toe, 20.0, CleanupConfig()).any()
    down[:] = False
    down[:14] = down[26:] = True  # a 0.6 s swing over about 0.4 m
    clear = swing_clearance(down, toe, 20.0, CleanupConfig())
    assert not clear[down].any() and clear[14:26].min() > 0
    step = float(np.linalg.norm(np.diff(toe[13:27, [0, 2]], axis=0), axis=-1).sum())
    assert clear.max() == pytest.approx(0.1 * step * np.sin(np.pi * 6 / 13), rel=1e-6)

    # through the clean-up: a walk whose swinging toe skims the floor gets its toe lifted
    raw, stance = walk_motion(20.0)
    raw.poses[:, 4:6, 0] *= 0.2  # hardly bent knees in the swing: the toe drags
    contacts = np.repeat(stance, 2, axis=1)  # heel and toe of each foot: the true stance
    poses, trans, _ = plant_feet(raw.poses, raw.trans, 20.0, contacts=contacts)
    for foot, toe in ((0, 10), (1, 11)):
        swing = ~stance[:, foot]
        mid = swing & np.roll(swing, 3) & np.roll(swing, -3)  # well inside a swing ...
        down = np.flatnonzero(stance[:, foot])
        mid[:down[0]] = mid[down[-1]:] = False  # ... between two footfalls, not at the clip's ends
        assert raw.joints()[mid, toe, 1].min() < 0.02
        assert Motion(20.0, trans, poses).joints()[mid, toe, 1].min() > 0.03
    assert np.array_equal(poses[:, UPPER], raw.poses[:, UPPER])


def test_a_lock_lowers_a_foot_only_while_it_stands():
    """Outside its lock the fade moves a joint over the floor and may lift it, never lower
    it: a foot eased down while it still travels would skim the floor."""
    from ude_core.post.cleanup import _offsets

    column = np.zeros(30, bool)
    column[10:20] = True
    moving = np.stack([np.linspace(0.0, 1.5, 30), np.full(30, 0.03), np.zeros(30)], axis=1)  # 3 cm up
    delta, weight = _offsets(column, [np.array([0.7, 0.01, 0.0])], moving, blend=5)
    assert np.allclose(delta[10:20, 1], -0.02)  # on the floor while locked
    assert np.all(delta[~column, 1] == 0.0)  # at its own height before and after
    assert abs(delta[8, 0]) > 0.05 and 0 < weight[8] < 1  # the fade still holds it back over the floor
    sunk = moving - [0.0, 0.05, 0.0]  # 2 cm under the floor: the fade lifts it out
    delta, _ = _offsets(column, [np.array([0.7, 0.0, 0.0])], sunk, blend=5)
    assert delta[8, 1] > 0.0 and delta[25, 1] == 0.0
