"""Drafts of a text segment: the one moving most like the retrieved clips is kept."""

import numpy as np
import pytest

from ude_core.errors import UDEError
from ude_core.inference import rerank
from ude_core.motion.skeleton import joints_from_poses


def _body(frames: int, velocity=(0.0, 0.0), turn: float = 0.0, start_heading: float = 0.0,
          start=(0.0, 0.0), arm_lift: float = 0.0) -> np.ndarray:
    """Rest-pose joints moved along the floor at `velocity` (forward, left) in the body's
    frame, turning `turn` rad/s, the start heading and place given, the right wrist raised."""
    rest = np.asarray(joints_from_poses(np.zeros((1, 24, 3)), np.zeros((1, 3))))[0]
    rest = rest - rest[0] + np.array([0.0, 0.95, 0.0])
    rest[21, 1] += arm_lift
    out = []
    pos = np.array([start[0], 0.0, start[1]], dtype=float)
    for t in range(frames):
        h = start_heading + turn * t / 20
        c, s = np.cos(h), np.sin(h)
        rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about +Y: +Z turns towards +X
        out.append(rest @ rot.T + pos)
        forward, left = rot @ np.array([0.0, 0.0, 1.0]), rot @ np.array([1.0, 0.0, 0.0])
        pos = pos + (velocity[0] * forward + velocity[1] * left) / 20
    return np.array(out)


def test_description_reads_travel_and_turns_in_the_bodys_own_frame():
    fwd = rerank.describe(_body(60, (1.2, 0.0)), 20.0)
    assert fwd[0] == pytest.approx(1.2, abs=0.05) and abs(fwd[1]) < 0.05 and fwd[2] == pytest.approx(1.2, abs=0.05)
    back = rerank.describe(_body(60, (-1.0, 0.0)), 20.0)
    assert back[0] == pytest.approx(-1.0, abs=0.05)
    left = rerank.describe(_body(60, turn=1.0), 20.0)
    right = rerank.describe(_body(60, turn=-1.0), 20.0)
    assert left[3] == pytest.approx(1.0, abs=0.05) and right[3] == pytest.approx(-1.0, abs=0.05)
    # wherever and whichever way the body starts, the same movement reads the same
    moved = rerank.describe(_body(60, (1.2, 0.0), start_heading=2.0, start=(3.0, -4.0)), 20.0)
    np.testing.assert_allclose(moved, fwd, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        rerank.describe(np.zeros((1, 24, 3)), 20.0)


def test_pick_keeps_the_draft_nearest_the_references():
    refs = np.stack([rerank.describe(_body(60, (1.3, 0.0)), 20.0), rerank.describe(_body(60, (1.1, 0.0)), 20.0)])
    drafts = np.stack([rerank.describe(_body(60, (3.0, 0.0)), 20.0), rerank.describe(_body(60, (1.2, 0.0)), 20.0),
                       rerank.describe(_body(60, turn=1.0), 20.0)])
    assert rerank.pick(drafts, refs) == 1
    assert rerank.pick(drafts, np.zeros((0, drafts.shape[1]))) == 0  # nothing retrieved: the first


def test_pick_weighs_what_the_references_agree_on():
    """The references never turn but differ in height by 0.8 m: a draft that turns at
    0.4 rad/s is further from them than one 0.2 m off the nearer one's height, though
    plain metres and radians would say otherwise."""
    refs = np.array([[0.0, 0.0], [0.0, 0.8]])  # (turning rate, height)
    drafts = np.array([[0.4, 0.4], [0.0, 1.0]])
    plain = np.linalg.norm(drafts[:, None] - refs[None], axis=-1).mean(1)
    assert plain.argmin() == 0 and rerank.pick(drafts, refs) == 1
    same = np.array([[0.0, 0.0], [0.0, 0.0]])  # no spread at all: the least spread keeps it finite
    assert rerank.pick(np.array([[0.01, 0.0], [0.0, 0.3]]), same) == 0


def test_drafts_in_the_pipeline(tmp_path, monkeypatch):
    """With retrieval, each take is one of its drafts, the one the references pick; one
    draft is the plain draw; a model without retrieval ignores the option."""
    from test_utt_additions import bundle_with_additions
    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import UDEPipeline
    from ude_core.models.bundle import init_bundle
    from ude_core.models.config import default_config

    pipe = UDEPipeline.load(bundle_with_additions(tmp_path / "m"))
    seg = [Segment("text", prompt="a person bows", seconds=2.0)]
    plain = pipe.generate(seg, Options(cleanup=False, samples=2))
    one = pipe.generate(seg, Options(cleanup=False, samples=2, drafts=1))
    assert all(np.array_equal(a.tokens, b.tokens) for a, b in zip(plain, one))
    drawn = pipe.generate(seg, Options(cleanup=False, samples=6))  # the same draws, unpicked
    many = pipe.generate(seg, Options(cleanup=False, samples=2, drafts=3))
    for take, m in enumerate(many):
        mine = [d.tokens for d in drawn[3 * take:3 * take + 3]]
        assert any(np.array_equal(m.tokens, t) for t in mine)
    # the draft kept is the one pick chooses, among that take's own three, against both clips
    seen = []

    def last(drafts, refs):
        seen.append((len(drafts), len(refs)))
        return len(drafts) - 1

    monkeypatch.setattr(rerank, "pick", last)
    picked = pipe.generate(seg, Options(cleanup=False, samples=2, drafts=3))
    assert seen == [(3, 2), (3, 2)]
    assert all(np.array_equal(m.tokens, drawn[3 * take + 2].tokens) for take, m in enumerate(picked))
    assert many[0].provenance["resolved"]["drafts"] == 3
    bare = UDEPipeline.load(init_bundle(tmp_path / "plain", default_config()))
    a = bare.generate(seg, Options(cleanup=False, drafts=4))[0]
    b = bare.generate(seg, Options(cleanup=False))[0]
    assert np.array_equal(a.tokens, b.tokens) and a.provenance["resolved"]["drafts"] == 1
    with pytest.raises(UDEError, match="drafts must be between 1 and 16"):
        pipe.generate(seg, Options(drafts=0))
