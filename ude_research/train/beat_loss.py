"""A beat loss for music windows: the body slows on the music's beats as much as in the
real pairing.

BAS counts a music beat as hit when a kinematic beat, a local minimum of the joints' mean
speed, lies near it. Token cross-entropy teaches that only through the token ids: a model
trained on it alone keeps no rhythm of its own (BAS at the random-beat control's level with
beat sync off). So on music steps the UTT's sampled tokens (straight-through
Gumbel-softmax, as the adversarial path) are decoded to joints and scored by

    ratio = mean speed on the beat frames / mean speed on the frames around them

(NEAR_BEAT frames either side), which is under 1 when the motion dips on the beats. The
real dance pairs dip to 0.930 of their speed around the beats (0.977 at random times);
against the whole window's mean, which an earlier form of this loss used, their ratio is
0.96-0.99 and a model that keeps no beat already matches it. The loss is how far the
generated window's ratio lies above the real window's (a hinge): the model is asked to be
as bound to the beat as the motion it learns from, not to stop dead on every beat.
"""

from __future__ import annotations

from ude_core.motion.beats import DIP_NEAR as NEAR_BEAT  # the run-time beat dip's window, differentiable here

MIN_BEATS = 2  # a window with fewer beats (a song's quiet end) says nothing of the beat


def frame_speed(joints):
    """(B, T, J, 3) joints -> (B, T) mean joint speed per frame in metres per frame, by
    central differences (one-sided at the ends), which also smooths a frame's jitter."""
    import torch

    if joints.shape[1] < 2:
        return joints.new_zeros(joints.shape[:2])
    padded = torch.cat([joints[:, :1], joints, joints[:, -1:]], dim=1)
    step = (padded[:, 2:] - padded[:, :-2]).norm(dim=-1).mean(-1)
    scale = joints.new_full((joints.shape[1],), 0.5)
    scale[0] = scale[-1] = 1.0  # the ends span one frame, not two
    return step * scale


def beat_ratio(joints, beats, valid):
    """joints (B, T, J, 3), beats (B, T) True on the motion frames nearest a music beat,
    valid (B, T) frames that count -> ((B,) ratio, (B,) True where the window has enough
    beats to be scored)."""
    import torch
    import torch.nn.functional as F

    speed = frame_speed(joints)
    beats = beats & valid
    b = beats.to(speed.dtype)
    near = F.max_pool1d(b[:, None], 2 * NEAR_BEAT + 1, stride=1, padding=NEAR_BEAT)[:, 0] * valid.to(speed.dtype)
    on_beat = (speed * b).sum(1) / b.sum(1).clamp_min(1.0)
    mean = (speed * near).sum(1) / near.sum(1).clamp_min(1.0)
    scored = (beats.sum(1) >= MIN_BEATS) & (mean > 1e-6)
    return torch.where(scored, on_beat / mean.clamp_min(1e-6), torch.ones_like(mean)), scored


def beat_loss(fake, real, beats, valid, mean, std) -> dict:
    """fake, real: normalised rot6d windows (B, T, 147), fake differentiable; beats, valid:
    (B, T) bool; mean, std: the dataset's (147,) tensors.
    -> {"beat": the hinge loss, "beat_ratio": the generated windows' mean ratio,
    "beat_ratio_real": the real ones'} (scalars, torch)."""
    import torch

    from ude_research.train.foot_loss import joints_from_features

    fake_ratio, scored = beat_ratio(joints_from_features(fake * std + mean), beats, valid)
    with torch.no_grad():
        real_ratio, _ = beat_ratio(joints_from_features(real * std + mean), beats, valid)
    w = scored.to(fake_ratio.dtype)
    n = w.sum().clamp_min(1.0)
    return {"beat": (torch.relu(fake_ratio - real_ratio) * w).sum() / n,
            "beat_ratio": (fake_ratio.detach() * w).sum() / n,
            "beat_ratio_real": (real_ratio * w).sum() / n}
