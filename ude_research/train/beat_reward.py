"""A beat reward on the UTT's own samples (`ude train utt --beat-reward WEIGHT`).

Teacher forcing feeds the UTT the real tokens, so a loss on its teacher-forced samples
(beat_loss.py) scores windows that already lie next to the real motion and asks little,
while at generation the UTT runs on its own draws. So on music steps each window is also
drawn REWARD_SAMPLES times from the start token, as generation draws it (the config's
top-k), decoded (with the window's beats for a decoder that hears them) and scored by

    reward = BAS(music beats, kinematic beats) - BAS(random beats, the same kinematic beats)

the random-beat control that music_check reports beside the BAS, so that a motion which
puts a kinematic beat everywhere gains nothing. The gradient is REINFORCE with the other
draws of the same window as baseline (advantage: reward minus the group's mean, over the
batch's spread), as Bailando's actor-critic rewards beat alignment on free-running samples.
"""

from __future__ import annotations

import numpy as np

REWARD_SAMPLES = 4  # draws per music window: their mean is the window's baseline
CONTROL_DRAWS = 8  # random-beat draws averaged per sample
MIN_BEATS = 2  # a window with fewer music beats says nothing of the beat


def sample_reward(joints, fps: float, beats, rng) -> float | None:
    """joints (T, 24, 3) world positions at `fps`; beats: music beats in motion frames
    (fractional) -> BAS minus the random-beat control (beats.bas_gain), or None with fewer
    than MIN_BEATS beats."""
    from ude_core.motion.beats import bas_gain

    return bas_gain(joints, fps, np.asarray(beats, np.float64), rng, CONTROL_DRAWS, music_fps=fps,
                    min_beats=MIN_BEATS)


def advantages(rewards, group: int) -> np.ndarray:
    """(B * group,) rewards, None where unscored, grouped by window -> advantages: each
    reward minus its group's mean over the spread of all of them; 0 for the unscored and
    for a group with fewer than two scored draws."""
    r = np.array([np.nan if v is None else v for v in rewards], np.float64).reshape(-1, group)
    scored = np.isfinite(r)
    count = scored.sum(1, keepdims=True)
    mean = np.where(count > 0, np.nansum(r, 1, keepdims=True) / np.maximum(count, 1), 0.0)
    a = np.where(scored & (count > 1), r - mean, 0.0)
    spread = a[scored & (count > 1)].std() if (scored & (count > 1)).any() else 0.0
    return (a / (spread + 1e-3)).reshape(-1)


def policy_loss(logits, tokens, mask, adv):
    """REINFORCE: -mean over the masked tokens of advantage x log p(token); logits (B, N, K),
    tokens and mask (B, N), adv (B,) -> scalar."""
    import torch.nn.functional as F

    logp = F.log_softmax(logits.float(), dim=-1).gather(-1, tokens[..., None])[..., 0]
    m = mask.to(logp.dtype)
    return -(adv[:, None].to(logp) * logp * m).sum() / m.sum().clamp_min(1.0)
