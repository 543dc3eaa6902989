"""Dance paired with synthetic music: the motion warped so its beats land on the music's.

A dance clip is paired with music from `music_synth` by warping the motion in time so
that its kinematic beats land on the music's beats (`beat_warp`): the music tempo is
chosen near the motion's own tempo (or half / double it), the motion is stretched as a
whole to that tempo, and each kinematic beat is pulled onto the nearest music beat by a
time warp through those anchors (`time_warp`; poses resampled with slerp). A purely
piecewise-linear warp puts a kink in the playback rate at every anchor, i.e. exactly at
a minimum of the joint speed, and the step in speed moves that minimum away (measured:
it lowered the Beat Align Score below the tempo-only stretch); the default warp keeps
the rate flat at the anchors and eases between them. Where the tempo-only stretch
still aligns better (steady walks, whose speed minima are shallow), `pair_with_music`
keeps that one. The Beat Align Score (`ude_core.motion.beats`) measures how well it worked.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ude_core.errors import UDEError
from ude_core.motion.beats import motion_bas, motion_beat_times, natural_tempo
from ude_core.motion.motion import Motion
from ude_core.post.time_warp import time_warp
from ude_research.data.music_synth import BPM_RANGE, GENRES, SAMPLE_RATE, Music, beat_grid, synthesize


@dataclass
class Warp:
    """A motion warped onto a steady beat grid, and the grid to render music on."""

    motion: Motion
    bpm: float
    offset: float  # a beat time of the music (beats at offset + k * 60 / bpm)
    scale: float  # global stretch: output seconds per source second
    src_anchors: np.ndarray  # source motion beat times that were moved onto music beats
    dst_anchors: np.ndarray  # where they landed (output seconds)
    uniform: Motion | None = None  # only stretched to the tempo, not locally warped
    uniform_offset: float = 0.0


def beat_warp(motion: Motion, bpm: float, *, ratio: float = 1.0, scale: float | None = None,
              beat_times: np.ndarray | None = None, tolerance: float = 0.4,
              max_stretch: float = 1.8, smooth: bool = True) -> Warp:
    """Warp `motion` so its kinematic beats fall on a steady grid of `bpm`.

    ratio: music beats per motion beat (2: a motion beat on every other music beat,
    0.5: two motion beats per music beat, the second landing on the half beat).
    scale: global stretch (default: the one that brings the motion's median beat
    interval onto the grid). A motion beat is moved onto the nearest grid point
    (beats, or half beats when ratio < 1) when it lies within `tolerance` of a grid
    step after the global stretch; local stretches stay within 1/max_stretch..max_stretch.
    """
    if bpm <= 0 or ratio <= 0:
        raise UDEError("tempo and beat ratio must be positive")
    beats = motion_beat_times(motion) if beat_times is None else np.asarray(beat_times, np.float64)
    duration = (motion.num_frames - 1) / motion.fps
    if duration <= 0:
        raise UDEError("motion is too short to warp")
    period = 60.0 / bpm
    grid = period * min(ratio, 1.0)  # where motion beats may land
    if scale is None:  # the motion's median beat interval becomes ratio * period
        nat = natural_tempo(beats)
        scale = 1.0 if nat is None else float(ratio * period / (60.0 / nat))
    u = beats * scale  # beat times after the global stretch
    # Phase: the grid offset that puts the most stretched beats close to grid points.
    phases = np.linspace(0, grid, 97)[:-1]
    d = (u[None, :] - phases[:, None] + grid / 2) % grid - grid / 2
    phase = float(phases[np.argmax(np.exp(-(d / (0.1 * grid)) ** 2).sum(1))]) if len(u) else 0.0
    # Snap each beat to its nearest grid point; one beat per grid point, the closest.
    src, dst = [], []
    if len(u):
        k = np.round((u - phase) / grid)
        target = phase + k * grid
        err = np.abs(u - target)
        best: dict[int, int] = {}
        for i in np.flatnonzero(err <= tolerance * grid):
            if int(k[i]) not in best or err[i] < err[best[int(k[i])]]:
                best[int(k[i])] = i
        for key in sorted(best):
            i = best[key]
            if src:  # keep local stretches plausible; drop a beat that would break them
                r = (target[i] - dst[-1]) / max(u[i] - src[-1] * scale, 1e-9)
                if not (1 / max_stretch <= r <= max_stretch):
                    continue
            src.append(beats[i])
            dst.append(target[i])
    src_a, dst_a = np.array(src), np.array(dst)
    # Anchors in stretched time: the ends move with their nearest beat (slope 1 outside).
    if len(src_a):
        s_all = np.concatenate([[0.0], src_a, [duration]])
        d_all = np.concatenate([[dst_a[0] - src_a[0] * scale], dst_a,
                                [dst_a[-1] + (duration - src_a[-1]) * scale]])
    else:
        s_all, d_all = np.array([0.0, duration]), np.array([0.0, duration * scale])
    keep = [0]
    for i in range(1, len(s_all)):  # a beat at the very start or end doubles an end anchor
        if s_all[i] - s_all[keep[-1]] > 1e-6 and d_all[i] - d_all[keep[-1]] > 1e-6:
            keep.append(i)
    s_all, d_all = s_all[keep], d_all[keep]
    shift = d_all[0]
    warped = time_warp(motion, s_all, d_all, fps=motion.fps, smooth=smooth)
    uniform = time_warp(motion, [0.0, duration], [0.0, duration * scale], fps=motion.fps)
    return Warp(warped, float(bpm), float((phase - shift) % period), scale, src_a, dst_a - shift,
                uniform, float(phase % period))


@dataclass
class Pair:
    """A motion warped onto synthesized music, with the evidence that it worked."""

    motion: Motion  # warped, 20 fps
    music: Music  # as long as the motion
    audio: np.ndarray  # (3 * frames, 438) features of the music
    bas_before: float  # original timing against this music's beats
    bas_uniform: float  # only stretched to the tempo, best phase
    bas_after: float  # the kept version (beat warp or tempo stretch), against the known beats
    bas_after_tracked: float  # after, against the beats librosa tracks in the audio features
    natural_bpm: float
    ratio: float
    info: dict = field(default_factory=dict)


def choose_tempo(natural_bpm: float, rng: np.random.Generator, jitter: float = 0.12):
    """A music tempo near the motion's own (x0.5, x1 or x2, then up to +-jitter), in
    BPM_RANGE. Returns (bpm, ratio) with ratio = music beats per motion beat."""
    options = []
    for ratio in (1.0, 2.0, 0.5):
        lo, hi = natural_bpm * ratio * (1 - jitter), natural_bpm * ratio * (1 + jitter)
        lo, hi = max(lo, BPM_RANGE[0]), min(hi, BPM_RANGE[1])
        if lo <= hi:
            options.append((ratio, lo, hi))
    if not options:  # very slow or very fast motion: the nearest end of the range
        bpm = float(np.clip(natural_bpm, *BPM_RANGE))
        return bpm, 1.0
    # Mostly the motion's own tempo; the doubled / halved one sometimes, for variety.
    weights = np.array([3.0 if r == 1.0 else 1.0 for r, _, _ in options])
    ratio, lo, hi = options[int(rng.choice(len(options), p=weights / weights.sum()))]
    return float(rng.uniform(lo, hi)), ratio


def pair_with_music(motion: Motion, seed: int, *, genre: str | None = None,
                    bpm: float | None = None, ratio: float | None = None, spread: float = 0.12) -> Pair:
    """Warp a 20 fps motion onto seeded synthetic music and compute its audio features.

    spread: how far (as a fraction) the chosen tempo may lie from the motion's own. A
    wide spread makes the same steps appear at many tempos, so that only the music can
    tell a model how fast to move."""
    from ude_core.conditions.audio import (
        AUDIO_FPS,
        AUDIO_FRAMES_PER_MOTION_FRAME,
        HOP_LENGTH,
        audio_features,
        music_beats,
    )

    if abs(motion.fps - 20.0) > 1e-6:
        raise UDEError(f"pairing expects 20 fps motion, got {motion.fps:g}")
    rng = np.random.default_rng(seed)
    beats = motion_beat_times(motion)
    nat = natural_tempo(beats)
    if nat is None:
        raise UDEError(f"motion has only {len(beats)} kinematic beats; at least 3 are needed")
    if bpm is None:
        bpm, ratio = choose_tempo(nat, rng, jitter=spread)
    elif ratio is None:
        ratio = min((0.5, 1.0, 2.0), key=lambda r: abs(np.log(bpm / (nat * r))))
    if genre is None:
        genre = sorted(GENRES)[int(rng.integers(len(GENRES)))]
    w = beat_warp(motion, bpm, ratio=ratio, beat_times=beats)
    meter = GENRES[genre].meter
    # The local warp can flatten shallow speed minima (a steady walk has minima only a
    # few per cent deep); where only stretching to the tempo aligns better, keep that.
    after = motion_bas(w.motion, beat_grid(w.motion.seconds, bpm, w.offset, meter)[0])
    uniform_beats = beat_grid(w.uniform.seconds, bpm, w.uniform_offset, meter)[0]
    uniform = motion_bas(w.uniform, uniform_beats)
    warped, offset, how = (w.motion, w.offset, "beats") if after >= uniform else (w.uniform, w.uniform_offset, "tempo")
    frames = warped.num_frames
    seconds = frames * AUDIO_FRAMES_PER_MOTION_FRAME * HOP_LENGTH / SAMPLE_RATE
    music = synthesize(seconds, bpm=bpm, genre=genre, seed=int(rng.integers(2 ** 31)), offset=offset)
    audio = audio_features(music.samples)[:frames * AUDIO_FRAMES_PER_MOTION_FRAME]
    if len(audio) < frames * AUDIO_FRAMES_PER_MOTION_FRAME:
        raise UDEError("audio features are shorter than the motion (internal error)")
    tracked = music_beats(audio) / AUDIO_FPS
    info = {"genre": genre, "bpm": round(float(bpm), 3), "meter": meter, "offset": round(float(offset), 4),
            "key": music.key, "music_seed": music.seed, "scale": round(w.scale, 4), "warp": how,
            "anchored_beats": int(len(w.src_anchors)), "motion_beats": int(len(beats))}
    return Pair(
        motion=warped, music=music, audio=np.ascontiguousarray(audio, np.float32),
        bas_before=motion_bas(motion, music.beats),
        bas_uniform=uniform, bas_after=motion_bas(warped, music.beats),
        bas_after_tracked=motion_bas(warped, tracked),
        natural_bpm=float(nat), ratio=float(ratio), info=info)


LEG_JOINTS = (1, 2, 4, 5, 7, 8, 10, 11)  # SMPL hips, knees, ankles, feet
SPINE = 3


def hold_legs(motion: Motion) -> Motion:
    """The motion from the waist up on still legs: a dance done "with the upper body only",
    which no capture in the data shows. The pelvis stays upright at its first place and the
    legs straight (SMPL's rest pose), so the feet never move; the pelvis's tilt and its twist
    off its heading pass to the spine, so the torso leans and turns as it did, but the
    dance's turns of the whole body are gone (over planted feet they would wring the waist)."""
    from ude_core.motion import rotations as rot
    from ude_core.motion.features import heading_yaw

    root = rot.axis_angle_to_matrix(motion.poses[:, 0].astype(np.float64))
    yaw = heading_yaw(root)
    heading = rot.axis_angle_to_matrix(np.stack([np.zeros_like(yaw), yaw, np.zeros_like(yaw)], -1))
    tilt = np.swapaxes(heading, -1, -2) @ root
    poses = motion.poses.astype(np.float64).copy()
    poses[:, SPINE] = rot.matrix_to_axis_angle(tilt @ rot.axis_angle_to_matrix(poses[:, SPINE]))
    poses[:, 0] = 0.0
    poses[:, list(LEG_JOINTS)] = 0.0
    trans = np.repeat(motion.trans[:1], motion.num_frames, axis=0)
    return replace(motion, poses=poses.astype(motion.poses.dtype), trans=trans.astype(motion.trans.dtype)).canonicalize()
