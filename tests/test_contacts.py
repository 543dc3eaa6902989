"""Foot contacts: detection on a synthetic walk with known footfalls, and the Motion field."""

from __future__ import annotations

import numpy as np
import pytest

from ude_core.motion.contacts import (CONTACT_NAMES, ContactConfig, detect_contacts, estimate_floor,
                               resample_contacts, spans)
from ude_core.motion.motion import Motion
from ude_core.motion.skeleton import Skeleton, joints_from_poses

PERIOD, STANCE = 1.2, 0.6  # seconds per stride; share of it a foot is down


def _smooth(x):
    x = np.clip(x, 0, 1)
    return x * x * (3 - 2 * x)


def walk_motion(fps: float = 20.0, seconds: float = 3.6, slide: float = 0.0) -> tuple[Motion, np.ndarray]:
    """A walk made through SMPL's forward kinematics, and the true stance of each foot (T, 2).

    Each leg swings forward with a bent knee for 40 % of the stride and sweeps back,
    nearly straight, while its foot is down. The pelvis travels so the planted foot stays
    put, plus `slide` m/s of foot sliding, and bobs so the lower foot is on the floor.
    """
    t = np.arange(int(round(seconds * fps))) / fps
    phi, leg = 0.25, 0.81
    poses = np.zeros((len(t), 24, 3))
    stance = np.zeros((len(t), 2), dtype=bool)
    for foot, (hip, knee, offset) in enumerate(((1, 4, 0.0), (2, 5, 0.5))):
        p = (t / PERIOD + offset) % 1.0
        down = p < STANCE
        s = np.where(down, p / STANCE, (p - STANCE) / (1 - STANCE))
        poses[:, hip, 0] = np.where(down, -phi + 2 * phi * s, phi - 2 * phi * _smooth(s))
        poses[:, knee, 0] = np.where(down, 0.05, 1.0 * np.sin(np.pi * s))
        stance[:, foot] = down
    speed = 2 * leg * np.sin(phi) / (STANCE * PERIOD) + slide
    trans = np.zeros((len(t), 3))
    trans[:, 1] = 1.0
    trans[:, 2] = speed * t
    j = joints_from_poses(poses, trans)
    ground = np.minimum(j[:, [7, 8], 1] - 0.06, j[:, [10, 11], 1]).min(axis=1)
    trans[:, 1] -= ground
    return Motion(fps, trans, poses), stance


def _edges_match(found, truth, tolerance):
    a, b = spans(found), spans(truth)
    assert len(a) == len(b), (a, b)
    for (s0, e0), (s1, e1) in zip(a, b):
        assert abs(s0 - s1) <= tolerance and abs(e0 - e1) <= tolerance, (a, b)


@pytest.mark.parametrize("fps", [20.0, 60.0])
def test_walk_footfalls_are_found(fps):
    m, stance = walk_motion(fps)
    c = detect_contacts(m.joints(), fps)
    assert c.shape == (m.num_frames, 4) and c.dtype == bool
    tol = int(round(0.1 * fps))  # a tenth of a second at either end of a footfall
    for foot in range(2):
        for col in (2 * foot, 2 * foot + 1):  # heel and toe
            _edges_match(c[:, col], stance[:, foot], tol)


def test_same_spans_in_seconds_at_any_frame_rate():
    c20 = detect_contacts(walk_motion(20.0)[0].joints(), 20.0)
    c60 = detect_contacts(walk_motion(60.0)[0].joints(), 60.0)
    back = resample_contacts(c60, 60.0, np.arange(len(c20)) / 20.0)
    assert (back == c20).mean() > 0.95


def test_a_stance_foot_gliding_under_the_body_is_still_a_contact():
    # a decoded walk's feet often slide while they carry the body: that is what the
    # clean-up must lock, so the detector must not wait for the foot to stop
    m, stance = walk_motion(20.0, slide=0.6)
    c = detect_contacts(m.joints(), 20.0)
    for foot in range(2):
        _edges_match(c[:, 2 * foot + 1], stance[:, foot], 2)


def test_a_foot_sweeping_fast_over_the_floor_is_no_contact():
    m, _ = walk_motion(20.0, slide=3.0)  # faster than any stance glides: a swing
    assert not detect_contacts(m.joints(), 20.0).any()


def test_hysteresis_keeps_a_hovering_foot_from_flickering():
    rng = np.random.default_rng(0)
    t = 200
    j = np.zeros((t, 24, 3))
    j[:, [7, 8], 1] = 0.06
    # the left toe hovers about the entry height, with noise either side of it
    j[:, 10, 1] = ContactConfig().height_on + rng.normal(0, 0.008, t)
    c = detect_contacts(j, 20.0)
    assert len(spans(c[:, 1])) <= 3
    assert c[:, [0, 2, 3]].all()  # the still, grounded joints are planted throughout


def test_a_foot_dragged_far_is_planted_anew():
    # a generated walk-back can drag a foot for seconds: past ContactConfig.max_drift from
    # where it was planted it is no contact, and it plants again after a step's swing
    fps, cfg = 20.0, ContactConfig()
    t = np.arange(200) / fps
    j = np.zeros((len(t), 24, 3))
    j[:, [7, 8], 1] = 0.06
    j[:, 7, 2] = -0.2 * t  # the left heel dragged back 2 m in 10 s; the right foot stands
    c = detect_contacts(j, fps)
    runs = spans(c[:, 0])
    assert len(runs) >= 4
    for s, e in runs:
        assert np.ptp(j[s:e, 7, 2]) <= cfg.max_drift
    for (_, e0), (s1, _) in zip(runs[:-1], runs[1:]):
        assert s1 - e0 == round(cfg.replant * fps)
    assert c[:, [1, 2, 3]].all()  # the joints that stay put are one contact throughout


def test_floor_is_found_under_a_floating_clip():
    m, _ = walk_motion(20.0)
    j = m.joints()
    j[..., 1] += 0.07
    assert abs(estimate_floor(j) - 0.07) < 0.01
    c = detect_contacts(j, 20.0, floor=estimate_floor(j))
    assert (c == detect_contacts(m.joints(), 20.0)).mean() > 0.97


def test_motion_file_keeps_contacts(tmp_path):
    m, stance = walk_motion(20.0)
    c = detect_contacts(m.joints(), 20.0)
    m.contacts = c
    m.save(tmp_path / "walk.npz")
    back = Motion.load(tmp_path / "walk.npz")
    assert back.contacts is not None and (back.contacts == c).all()
    # old files have none, and still load
    Motion(20.0, m.trans, m.poses).save(tmp_path / "old.npz")
    assert Motion.load(tmp_path / "old.npz").contacts is None


def test_mirror_and_resample_carry_contacts():
    m, _ = walk_motion(20.0)
    m.contacts = detect_contacts(m.joints(), 20.0)
    mirrored = m.mirror()
    assert (mirrored.contacts[:, :2] == m.contacts[:, 2:]).all()
    assert (mirrored.contacts[:, 2:] == m.contacts[:, :2]).all()
    assert (detect_contacts(mirrored.joints(), 20.0) == mirrored.contacts).mean() > 0.97
    r = m.resample(60.0)
    assert r.contacts.shape == (r.num_frames, 4)
    assert abs(r.contacts.mean() - m.contacts.mean()) < 0.03


def test_bad_contacts_shape_is_refused():
    from ude_core.errors import UDEError

    m, _ = walk_motion(20.0)
    with pytest.raises(UDEError, match="contacts"):
        Motion(20.0, m.trans, m.poses, contacts=np.zeros((3, 4), bool))


def test_names():
    assert CONTACT_NAMES == ("left_heel", "left_toe", "right_heel", "right_toe")
    assert Skeleton().offsets.shape == (24, 3)
