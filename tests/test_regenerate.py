"""UDEPipeline.regenerate: one segment drawn again, the frames before it kept bit for bit."""

from dataclasses import replace

import numpy as np
import pytest

from ude_core.errors import UDEError
from ude_core.inference.job import Options, Segment, segment_seed
from ude_core.inference.pipeline import PREFIX_TOKENS
from ude_core.inference.splice import BLEND_FRAMES, splice
from ude_core.motion import rotations as rot
from ude_core.motion.motion import Motion
from test_pipeline import model_dir, pipe, song, spy_prefixes  # noqa: F401  (a random model, 10.5 s of 120 BPM)


@pytest.fixture(scope="module")
def chain(song):
    return [Segment("text", prompt="a person waves with the left hand", seconds=3.0),
            Segment("audio", path=str(song), start=0.6, end=4.5),
            Segment("text", prompt="someone walks forward", seconds=2.0)]


@pytest.fixture(scope="module")
def take(pipe, chain):
    (m,) = pipe.generate(chain, Options(seed=1))
    return m


def _kept_tokens(m, index):
    return sum(s["tokens"] for s in m.provenance["segments"][:index])


def test_the_segments_before_keep_their_frames_exactly(pipe, chain, take):
    new = pipe.regenerate(take.tokens, chain, 1, Options(seed=1), seed=99)
    b = int(take.segments[1][0])
    np.testing.assert_array_equal(new.poses[:b], take.poses[:b])
    np.testing.assert_array_equal(new.trans[:b], take.trans[:b])
    np.testing.assert_array_equal(new.contacts[:b], take.contacts[:b])
    kept = _kept_tokens(take, 1)
    np.testing.assert_array_equal(new.tokens[:kept], take.tokens[:kept])
    assert not np.array_equal(new.tokens[kept:], take.tokens[kept:])
    assert not np.allclose(new.poses[b:], take.poses[b:])
    assert new.segments.tolist() == take.segments.tolist() and new.texts == take.texts
    seeds = [s["seed"] for s in new.provenance["segments"]]
    assert seeds == [segment_seed(1, 0), 99, segment_seed(1, 2)] and new.provenance["regenerated"] == 1


def test_the_first_segment_drawn_again_changes_from_the_start(pipe, chain, take):
    new = pipe.regenerate(take.tokens, chain, 0, Options(seed=1), seed=5)
    assert not np.allclose(new.poses[:20], take.poses[:20])
    assert len(new.tokens) == len(take.tokens)


def test_its_own_seed_again_gives_the_same_take(pipe, chain, take):
    """Each segment has its own random stream: drawing segment 1 again with its own seed
    (and the later ones with theirs) rebuilds generate's take exactly."""
    same = pipe.regenerate(take.tokens, chain, 1, Options(seed=1))
    np.testing.assert_array_equal(same.tokens, take.tokens)
    np.testing.assert_array_equal(same.poses, take.poses)
    np.testing.assert_array_equal(same.trans, take.trans)


def test_the_new_segment_starts_from_the_kept_prefix(pipe, chain, take, monkeypatch):
    seen = spy_prefixes(pipe, monkeypatch)
    pipe.regenerate(take.tokens, chain, 2, Options(seed=1), seed=3)
    kept = _kept_tokens(take, 2)
    np.testing.assert_array_equal(seen[0][0].numpy(), take.tokens[kept - PREFIX_TOKENS:kept])


def test_an_edited_prompt_and_length(pipe, chain, take):
    edited = chain[:2] + [replace(chain[2], prompt="a person jumps", seconds=3.0)]
    new = pipe.regenerate(take.tokens, edited, 2, Options(seed=1), seed=4, previous_segments=chain)
    b = int(take.segments[2][0])
    np.testing.assert_array_equal(new.poses[:b], take.poses[:b])
    assert new.texts[2] == "a person jumps" and new.segments[2][1] - new.segments[2][0] > take.segments[2][1] - b
    assert new.provenance["segments"][2]["prompt"] == "a person jumps"


def test_an_edited_music_range_keeps_the_text_before(pipe, chain, take, song):
    """The text before keeps its length (its join was made for the old range); the new
    range starts as far from its asked start as the old one did, so the music keeps its
    place on the timeline."""
    edited = [chain[0], replace(chain[1], start=1.6, end=5.0), chain[2]]
    new = pipe.regenerate(take.tokens, edited, 1, Options(seed=1), seed=4, previous_segments=chain)
    b = int(take.segments[1][0])
    np.testing.assert_array_equal(new.poses[:b], take.poses[:b])
    old_music, new_music = take.provenance["segments"][1], new.provenance["segments"][1]
    assert new_music["start"] - 1.6 == pytest.approx(old_music["start"] - 0.6, abs=1e-6)


def test_the_diffusion_decoder_keeps_each_takes_frames(pipe, chain):
    options = Options(seed=2, samples=2, decoder="dmd", steps=2)
    takes = pipe.generate(chain, options)
    new = pipe.regenerate(takes[1].tokens, chain, 2, options, seed=8, take=1)
    b = int(takes[1].segments[2][0])
    np.testing.assert_array_equal(new.poses[:b], takes[1].poses[:b])
    assert new.provenance["take"] == 1


def test_regenerating_twice_keeps_the_first_result(pipe, chain, take):
    """A regenerated take is spliced: its frames come from its motion, not its tokens alone."""
    first = pipe.regenerate(take.tokens, chain, 1, Options(seed=1), seed=11)
    segments = [replace(s, seed=p["seed"]) for s, p in zip(chain, first.provenance["segments"])]
    second = pipe.regenerate(first.tokens, segments, 2, Options(seed=1), seed=12, previous_motion=first)
    b = int(first.segments[2][0])
    np.testing.assert_array_equal(second.poses[:b], first.poses[:b])
    np.testing.assert_array_equal(second.trans[:b], first.trans[:b])
    with pytest.raises(UDEError, match="is not the one"):
        pipe.regenerate(take.tokens, segments, 2, Options(seed=1), previous_motion=first)


def test_no_pop_at_the_join(pipe, chain, take):
    new = pipe.regenerate(take.tokens, chain, 2, Options(seed=1, cleanup=False), seed=7)
    b = int(new.segments[2][0])
    joints = new.joints()
    step = np.linalg.norm(np.diff(joints, axis=0), axis=2).max(axis=1)
    assert step[b - 1] <= 1.5 * max(step[b - 4:b - 1].max(), step[b:b + 3].max())


@pytest.mark.parametrize("call, message", [
    (lambda p, c, t: p.regenerate(t.tokens, c, 3, Options(seed=1)), "no segment 3"),
    (lambda p, c, t: p.regenerate(t.tokens[:-1], c, 1, Options(seed=1)), "tokens but its segments"),
    (lambda p, c, t: p.regenerate(t.tokens + 10_000, c, 1, Options(seed=1)), "codebook"),
    (lambda p, c, t: p.regenerate(t.tokens.astype(float), c, 1, Options(seed=1)), "whole numbers"),
    (lambda p, c, t: p.regenerate(t.tokens, c, 1, Options(seed=1), take=1), "take 1"),
    (lambda p, c, t: p.regenerate(t.tokens, c, 1, Options(seed=1), seed=-1), "seed must be"),
])
def test_bad_requests_are_one_line_errors(pipe, chain, take, call, message):
    with pytest.raises(UDEError, match=message) as e:
        call(pipe, chain, take)
    assert "\n" not in str(e.value)


def _walk(n=40, fps=20.0):
    t = np.arange(n) / fps
    poses = np.zeros((n, 24, 3))
    poses[:, 1, 0] = 0.5 * np.sin(2 * np.pi * t)
    poses[:, 2, 0] = -0.5 * np.sin(2 * np.pi * t)
    trans = np.stack([np.zeros(n), np.full(n, 0.9), 1.2 * t], 1)
    return Motion(fps, trans, poses)


def test_splice_moves_the_new_motion_onto_the_kept_frame():
    old = _walk()
    turn = rot.axis_angle_to_matrix(np.array([0.0, 0.2, 0.0]))
    poses = old.poses.copy()
    poses[:, 0] = rot.matrix_to_axis_angle(turn @ rot.axis_angle_to_matrix(poses[:, 0].astype(np.float64)))
    new = replace(old, trans=old.trans + [0.1, 0.05, -0.2], poses=poses)
    b = 15
    out = splice(old, new, b)
    np.testing.assert_array_equal(out.poses[:b], old.poses[:b])
    # right after the join it carries on from the kept frame: no jump
    assert np.abs(out.trans[b] - old.trans[b]).max() < 0.01 and np.abs(out.poses[b] - old.poses[b]).max() < 0.02
    # then it is the new motion, moved on the floor by the offset at the join, height and turn faded out
    after = b + BLEND_FRAMES
    np.testing.assert_allclose(out.poses[after:], new.poses[after:], atol=1e-5)
    np.testing.assert_allclose(out.trans[after:], new.trans[after:] + [-0.1, 0.0, 0.2], atol=1e-5)
    with pytest.raises(ValueError):
        splice(old, new, 0)
