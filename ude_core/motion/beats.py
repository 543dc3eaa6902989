"""Kinematic beats and the Beat Align Score, on world joint positions (T, 24, 3), metres, Y up.

- `motion_beats`: local minima of the mean joint speed smoothed with a Gaussian (sigma 5
  frames).
- `beat_align_score`: mean over music beats of exp(-d^2 / (2 * 3^2)), d the distance in
  frames to the nearest motion beat.
- `music_beat_align_score` does it at the music's 60 fps (the rate of the AIST++ /
  Bailando definition) by interpolating 20 fps joints to 60 fps, so sigma 3 means 50 ms
  as in the papers. `motion_bas` is the same for a Motion against beat times in seconds.
- `bas_gain`: the score minus the score against as many random beats (the beat reward of
  training); `beat_dip`: the raw speed on the beats over the speed near them;
  `beat_gain`: both beyond chance (music drafts).

Beat sync uses these at run time; the evaluation reports the same numbers.
"""

from __future__ import annotations

import numpy as np

from .motion import Motion

BAS_SIGMA = 3.0  # frames, at the rate the score is computed at
BEAT_SMOOTHING_SIGMA = 5.0  # frames
BAS_FPS = 60  # the music features' rate; the AIST++/Bailando score is defined at 60 fps
DIP_FPS = 20  # beat_dip's rate: the motion's own
# frames either side of a beat (0.15 s) that beat_dip compares the beat with: a kinematic
# beat the BAS counts lies within (training's beat loss takes the same window)
DIP_NEAR = 3


def check_joints(joints) -> np.ndarray:
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (24, 3):
        raise ValueError(f"joint positions must have shape (T, 24, 3), got {j.shape}")
    if len(j) < 1:
        raise ValueError("motion has no frames")
    if not np.isfinite(j).all():
        raise ValueError("joint positions contain NaN or infinite values")
    return j


def motion_beats(joints, sigma: float = BEAT_SMOOTHING_SIGMA) -> np.ndarray:
    """Frame indices of the local minima of the smoothed mean joint speed."""
    from scipy.ndimage import gaussian_filter1d

    j = check_joints(joints)
    if len(j) < 3:
        return np.zeros(0, dtype=np.int64)
    # central differences, so speed[i] belongs to frame i
    speed = gaussian_filter1d(np.linalg.norm(np.gradient(j, axis=0), axis=-1).mean(axis=1), sigma)
    # strictly below the previous frame, not above the next: a flat bottom two frames
    # wide (a pause exactly between frames) still counts once
    inner = (speed[1:-1] < speed[:-2]) & (speed[1:-1] <= speed[2:])
    return (np.flatnonzero(inner) + 1).astype(np.int64)


def beat_align_score(music_beat_frames, motion_beat_frames, sigma: float = BAS_SIGMA) -> float | None:
    """Mean over music beats of exp(-d^2 / (2 sigma^2)), d the distance to the nearest
    motion beat; both in frames of one rate. None when there is no music beat; 0 when
    the motion has no beat."""
    music = np.asarray(music_beat_frames, dtype=np.float64).reshape(-1)
    motion = np.asarray(motion_beat_frames, dtype=np.float64).reshape(-1)
    if music.size == 0:
        return None
    if motion.size == 0:
        return 0.0
    d = np.abs(music[:, None] - motion[None, :]).min(axis=1)
    return float(np.exp(-d ** 2 / (2.0 * sigma ** 2)).mean())


def resample_joints(joints, fps: float, target_fps: float) -> np.ndarray:
    """Linear interpolation of joint positions onto frames at `target_fps`, same start time."""
    j = check_joints(joints)
    if len(j) < 2 or abs(fps - target_fps) < 1e-9:
        return j
    t = np.arange(int(np.floor((len(j) - 1) * target_fps / fps + 1e-6)) + 1) * (fps / target_fps)
    i0 = np.minimum(np.floor(t).astype(int), len(j) - 2)
    w = (t - i0)[:, None, None]
    return j[i0] * (1 - w) + j[i0 + 1] * w


def music_beat_align_score(joints, fps: float, music_beat_frames, music_fps: float = BAS_FPS,
                           rate: float = BAS_FPS) -> float | None:
    """Beat Align Score of a motion at `fps` against beats given as music frames (60 fps,
    as `audio.music_beats` returns them, frame 0 at the motion's first frame). Both are
    brought to `rate` frames per second; music beats after the motion's end are ignored."""
    j = resample_joints(joints, fps, rate)
    music = np.asarray(music_beat_frames, dtype=np.float64).reshape(-1) * (rate / music_fps)
    music = music[(music >= 0) & (music <= len(j) - 1)]
    return beat_align_score(music, motion_beats(j))


def _music_frames(music_beat_frames, music_fps: float, rate: float, frames: int) -> np.ndarray:
    music = np.asarray(music_beat_frames, dtype=np.float64).reshape(-1) * (rate / music_fps)
    return music[(music >= 0) & (music <= frames - 1)]


def bas_gain(joints, fps: float, music_beat_frames, rng, draws: int = 8, music_fps: float = BAS_FPS,
             min_beats: int = 2) -> float | None:
    """How far a motion keeps the music's beat beyond chance: its Beat Align Score against
    the music beats (music frames, 60 fps) minus the mean against as many beats at uniformly
    random times (`draws` sets from `rng`), so that a motion with a kinematic beat
    everywhere gains nothing. None with fewer than `min_beats` beats within the motion."""
    j = resample_joints(joints, fps, BAS_FPS)
    music = _music_frames(music_beat_frames, music_fps, BAS_FPS, len(j))
    if len(music) < min_beats:
        return None
    motion = motion_beats(j)
    chance = np.mean([beat_align_score(np.sort(rng.uniform(0, len(j) - 1, len(music))), motion)
                      for _ in range(draws)])
    return beat_align_score(music, motion) - float(chance)


def beat_dip(joints, fps: float, music_beat_frames, music_fps: float = BAS_FPS) -> float | None:
    """The body's slowing on the beats, apart from the BAS's smoothed minima: the raw mean
    joint speed on the frames (at DIP_FPS) nearest the music beats over that on the frames
    within DIP_NEAR of them; under 1 when the body slows on the beats (real dance pairs
    about 0.95). None with fewer than two beats within the motion."""
    j = resample_joints(joints, fps, DIP_FPS)
    if len(j) < 2:
        return None
    at = np.unique(np.rint(_music_frames(music_beat_frames, music_fps, DIP_FPS, len(j))).astype(np.int64))
    if len(at) < 2:
        return None
    speed = np.linalg.norm(np.gradient(j, axis=0), axis=-1).mean(axis=1)
    near = np.zeros(len(j), bool)
    for k in range(-DIP_NEAR, DIP_NEAR + 1):
        near[np.clip(at + k, 0, len(j) - 1)] = True
    around = speed[near].mean()
    return float(speed[at].mean() / around) if around > 1e-9 else None


def beat_gain(joints, fps: float, music_beat_frames, rng, draws: int = 8, music_fps: float = BAS_FPS) -> float | None:
    """Both measures of keeping the beat beyond chance, summed: `bas_gain` (kinematic beats
    near the music's) and how much deeper the body slows on the music's beats than on as
    many random ones (`beat_dip`). Picking by one alone moves mostly that one."""
    gain = bas_gain(joints, fps, music_beat_frames, rng, draws, music_fps)
    dip = beat_dip(joints, fps, music_beat_frames, music_fps)
    if gain is None or dip is None:
        return None
    return gain + random_beat_dip(joints, fps, music_beat_frames, rng, draws, music_fps) - dip


def random_beat_dip(joints, fps: float, music_beat_frames, rng, draws: int = 8, music_fps: float = BAS_FPS) -> float:
    """`beat_dip` against as many beats at uniformly random times, mean of `draws` sets."""
    frames = (len(check_joints(joints)) - 1) * music_fps / fps
    beats = np.asarray(music_beat_frames, dtype=np.float64).reshape(-1)
    n = max(int(((beats >= 0) & (beats <= frames)).sum()), 2)
    chance = [beat_dip(joints, fps, rng.uniform(0, frames, n), music_fps) for _ in range(draws)]
    chance = [c for c in chance if c is not None]
    return float(np.mean(chance)) if chance else 1.0


def motion_beat_times(motion: Motion) -> np.ndarray:
    """Kinematic beat times in seconds, found on 60 fps joints (the BAS protocol)."""
    return motion_beats(resample_joints(motion.joints(), motion.fps, BAS_FPS)) / BAS_FPS


def motion_bas(motion: Motion, music_beat_times) -> float:
    """Beat Align Score of `motion` against music beats given in seconds: the evaluation's
    `music_beat_align_score`, so the data build and `ude eval` report one number."""
    beats = np.asarray(music_beat_times, dtype=np.float64) * BAS_FPS
    score = music_beat_align_score(motion.joints(), motion.fps, beats, music_fps=BAS_FPS)
    return 0.0 if score is None else score


def natural_tempo(beat_times: np.ndarray) -> float | None:
    """The motion's own tempo in BPM: 60 / the median interval between its beats
    (None when it has fewer than three beats)."""
    beat_times = np.asarray(beat_times, dtype=np.float64)
    if len(beat_times) < 3:
        return None
    ibi = np.median(np.diff(beat_times))
    return float(60.0 / ibi) if ibi > 0 else None
