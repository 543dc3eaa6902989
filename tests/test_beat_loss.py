"""The music steps' beat loss (ude_research/train/beat_loss.py), on motions built so that
the answer is known: a body gliding at a steady speed, and one that slows on the beats."""

import numpy as np
import pytest
import torch

from ude_core.motion.features import encode
from ude_core.motion.motion import Motion
from ude_research.train.beat_loss import beat_loss, beat_ratio, frame_speed

T, BEATS = 80, np.arange(5, 80, 10)  # 4 s at 20 fps, a beat every half second


def glide(speed):
    """A rigid body (rest pose) moving along +Z at `speed` (T,) metres per frame."""
    trans = np.zeros((T, 3))
    trans[:, 1], trans[:, 2] = 0.9, np.concatenate([[0.0], np.cumsum(speed[1:])])
    return Motion(20, trans, np.zeros((T, 24, 3)))


def pulse():
    """Slow on each beat (0.2 of full speed), full speed half a beat away."""
    phase = (np.arange(T) - BEATS[0]) / 10.0
    return 0.05 * (0.6 - 0.4 * np.cos(2 * np.pi * phase))


def beats_mask(frames=BEATS):
    m = torch.zeros(1, T, dtype=torch.bool)
    m[0, frames] = True
    return m


def test_frame_speed_of_a_steady_glide_is_its_speed():
    joints = torch.from_numpy(glide(np.full(T, 0.03)).joints()).float()[None]
    torch.testing.assert_close(frame_speed(joints), torch.full((1, T), 0.03), atol=1e-5, rtol=0)


def test_ratio_is_one_for_a_steady_glide_and_low_for_a_pulse_on_the_beats():
    valid = torch.ones(1, T, dtype=torch.bool)
    steady = torch.from_numpy(glide(np.full(T, 0.03)).joints()).float()[None]
    on = torch.from_numpy(glide(pulse()).joints()).float()[None]
    r, scored = beat_ratio(steady, beats_mask(), valid)
    assert scored.item() and r.item() == pytest.approx(1.0, abs=1e-4)
    r, _ = beat_ratio(on, beats_mask(), valid)
    assert r.item() < 0.6  # against the frames around the beats, not the whole window
    r, _ = beat_ratio(on, beats_mask(BEATS[:-1] + 5), valid)  # slowing between the beats
    assert r.item() > 1.3
    _, scored = beat_ratio(on, beats_mask(BEATS[:1]), valid)  # one beat: not scored
    assert not scored.item()


def features(motion, mean, std):
    return ((torch.from_numpy(encode(motion, "rot6d")).float() - mean) / std)[None]


def test_loss_is_zero_when_as_bound_as_the_real_window_and_its_gradient_slows_the_beats():
    valid = torch.ones(1, T, dtype=torch.bool)
    real_motion = glide(pulse())
    raw = torch.from_numpy(encode(real_motion, "rot6d")).float()
    mean, std = raw.mean(0), raw.std(0).clamp_min(1e-3)
    real = features(real_motion, mean, std)
    same = beat_loss(real.clone().requires_grad_(), real, beats_mask(), valid, mean, std)
    assert same["beat"].item() == pytest.approx(0.0, abs=1e-5)
    fake = features(glide(np.full(T, 0.03)), mean, std).requires_grad_()
    terms = beat_loss(fake, real, beats_mask(), valid, mean, std)
    assert terms["beat_ratio"].item() == pytest.approx(1.0, abs=1e-3) and terms["beat_ratio_real"].item() < 0.6
    terms["beat"].backward()
    stepped = (fake - 0.5 * fake.grad / fake.grad.norm()).detach()
    after = beat_loss(stepped, real, beats_mask(), valid, mean, std)
    assert after["beat_ratio"].item() < terms["beat_ratio"].item()


def test_frames_past_the_window_do_not_count():
    """Padding after a window's end (edge-padded tokens) changes neither speed nor beats."""
    speed = pulse()
    wild = speed.copy()
    wild[41:] = 0.3  # a run after the window's end
    valid = torch.zeros(1, T, dtype=torch.bool)
    valid[0, :40] = True
    beats = beats_mask(np.concatenate([BEATS[:4], [T - 1]]))
    a, _ = beat_ratio(torch.from_numpy(glide(speed).joints()).float()[None], beats, valid)
    b, _ = beat_ratio(torch.from_numpy(glide(wild).joints()).float()[None], beats, valid)
    assert a.item() == pytest.approx(b.item(), abs=1e-5) and a.item() < 0.6


def test_the_loss_ratio_is_the_run_time_beat_dip():
    """beat_ratio (differentiable, training) and beats.beat_dip (numpy, music drafts and
    music_check) are one measure: the same number on the same motion and beats."""
    from ude_core.motion.beats import beat_dip

    rng = np.random.default_rng(0)
    j = np.cumsum(rng.normal(0, 0.01, (T, 24, 3)), axis=0)
    beats = torch.zeros(1, T, dtype=torch.bool)
    beats[0, BEATS] = True
    ratio, scored = beat_ratio(torch.from_numpy(j)[None], beats, torch.ones_like(beats))
    assert bool(scored[0])
    assert float(ratio[0]) == pytest.approx(beat_dip(j, 20.0, BEATS * 3.0), rel=1e-6)
