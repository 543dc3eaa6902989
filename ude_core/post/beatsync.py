"""Beat sync: motion from music moves at the music's tempo and lands on its beats.

The trained UTT writes plausible dance and steps from music but keeps its own pace (about
`UDEConfig.beat_sync_bpm` kinematic beats per minute) whatever the tempo, and its
beats fall where they fall. Beat sync does in the pipeline what the data build does to
make the training pairs (ude_research.data.music_pairs.pair_with_music):

1. `plan`: from the beats tracked in the music's features (column 53), choose how many
   music beats one motion beat spans (1, or 2 for fast music, 0.5 for very slow) so
   that the motion's pace lies nearest the model's own, and the `scale` that gets there.
2. `stretch_features`: the model hears the music slowed or sped by `scale` (features
   resampled in time, beats re-placed, tempogram recomputed) and writes `scale` times as
   many tokens, at its own pace.
3. `sync_span`: the decoded motion is played back `scale` times faster, so that it
   lasts as long as the music again, and time-warped (smoothly, each step between beats
   stretched by at most 35-50 %) so that its kinematic beats land on the beats it should
   hit; `snap` pairs the two beat sequences by dynamic programming, so a motion that
   runs a little slow or fast for a while still lands beat after beat.
4. `accent`: the network's own beats are irregular and shallow (a tempo detector finds
   no steady pace in them), so the motion is also re-timed to ease into every beat it
   should hit (every music beat, every other one or every half, as the plan says): its
   playback rate dips by `Options.beat_accent` around each and rises between them. The
   poses stay the network's; only their timing gets the pulse a dancer gives them.

Off with `Options.beat_sync = False` (`--no-beat-sync`): the motion is then the model's
alone, as `ude eval` measures it with that flag.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..motion.motion import Motion

RATIOS = (1.0, 2.0, 0.5)  # music beats per motion beat; ties go to the first
MAX_SCALE = 2.0  # never ask the model for more than twice (or less than half) the tokens
MAX_STRETCHES = (1.35, 1.5)  # local warp limits tried (see sync_span)
STRETCH_COST, MISS_COST, EXTRA_COST = 4.0, 1.0, 0.5  # snap's alignment costs (see snap)
SNAP_WINDOW = 5.0  # snap: seconds ahead it looks for the next anchor (see snap)
ACCENT_WIDTH = 0.15  # the rate dip's standard deviation, in beat intervals: a short ease, not a sway


@dataclass(frozen=True)
class SyncPlan:
    """How one audio segment is synced (times in seconds from the segment's start)."""

    beats: np.ndarray  # music beat times
    music_bpm: float
    ratio: float  # music beats per motion beat
    scale: float  # model seconds per output second (> 1: the model's motion is sped up)

    @property
    def motion_bpm(self) -> float:
        """The pace the synced motion aims at, in motion beats per minute."""
        return self.music_bpm / self.ratio


def plan(beat_times, model_bpm: float) -> SyncPlan | None:
    """The sync for music with these beat times, for a model whose own pace is
    `model_bpm`; None when the music has too few beats to have a tempo."""
    from ..motion.beats import natural_tempo

    beats = np.asarray(beat_times, dtype=np.float64)
    bpm = natural_tempo(beats)
    if bpm is None or not model_bpm > 0:
        return None
    ratio = min(RATIOS, key=lambda r: abs(np.log(bpm / r / model_bpm)))
    scale = float(np.clip(bpm / ratio / model_bpm, 1 / MAX_SCALE, MAX_SCALE))
    return SyncPlan(beats=beats, music_bpm=float(bpm), ratio=float(ratio), scale=scale)


def stretch_features(raw: np.ndarray, scale: float, block: int = 8192) -> np.ndarray:
    """Raw 60 fps audio features (N, 438) as if the music played `1 / scale` times as
    fast: round(N * scale) frames, beats moved with it, tempogram of the new onsets
    (it measures periods in frames: stretched rows would keep the old tempo)."""
    from ..conditions.audio import BEAT_COLUMN, ONSET_COLUMN, TEMPOGRAM_COLUMNS, tempogram

    raw = np.asarray(raw, dtype=np.float32)
    n = raw.shape[0]
    m = max(1, int(round(n * scale)))
    if m == n:
        return raw.copy()
    out = np.empty((m, raw.shape[1]), np.float32)
    for r0 in range(0, m, block):  # in blocks: a long song's temporaries stay small
        src = np.minimum(np.arange(r0, min(m, r0 + block)) / scale, n - 1)  # source frame of each row
        i0 = np.floor(src).astype(np.int64)
        w = (src - i0)[:, None].astype(np.float32)
        out[r0:r0 + len(src)] = raw[i0] * (1 - w) + raw[np.minimum(i0 + 1, n - 1)] * w
    out[:, BEAT_COLUMN] = 0.0
    beats = np.rint(np.flatnonzero(raw[:, BEAT_COLUMN] > 0.5) * scale).astype(np.int64)
    out[beats[beats < m], BEAT_COLUMN] = 1.0
    out[:, TEMPOGRAM_COLUMNS] = tempogram(out[:, ONSET_COLUMN])
    return np.nan_to_num(out, copy=False)


def snap(motion_beats, target_beats, duration: float, max_stretch: float = 1.5,
         edge: float = 0.15, reach: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Anchors (src, dst) from 0 to `duration` that move motion beats onto target beats.

    The two beat sequences are aligned in order by dynamic programming: each anchor pairs
    one motion beat with one target beat at most `reach` seconds from it, and between
    anchors the motion plays at one rate within `max_stretch` of the plain playback. The
    alignment minimises STRETCH_COST x the squared log rate of every step, plus
    MISS_COST for every target beat no motion beat lands on and EXTRA_COST for every
    motion beat left between anchors. (A nearest-beat match, anchor by anchor, cannot
    see that the motion runs slower or faster than the music for a while: it pairs
    beats that drift apart, or none.) Beats within `edge` seconds of either end stay:
    the ends are fixed, so that chained segments still meet.
    """
    u = np.unique(np.asarray(motion_beats, dtype=np.float64))  # sorted, and no step of zero length
    b = np.unique(np.asarray(target_beats, dtype=np.float64))
    u = np.concatenate([[0.0], u[(u > edge) & (u < duration - edge)], [duration]])
    b = np.concatenate([[0.0], b[(b > edge) & (b < duration - edge)], [duration]])
    m, n = len(u) - 1, len(b) - 1  # the end anchors: u[m], b[n]
    limit = np.log(max_stretch)
    cost = np.full((m + 1, n + 1), np.inf)
    cost[0, 0] = 0.0
    link = np.zeros((m + 1, n + 1, 2), np.int64)

    def relax(i: int, j: int, i2: int, j2: np.ndarray) -> bool:
        """Anchor (i, j) followed by (i2, each of j2): keep the cheaper ways; any allowed?"""
        rate = np.log((b[j2] - b[j]) / (u[i2] - u[i]))
        c = cost[i, j] + STRETCH_COST * rate ** 2 + MISS_COST * (j2 - j - 1) + EXTRA_COST * (i2 - i - 1)
        c[np.abs(rate) > limit] = np.inf
        better = c < cost[i2, j2]
        cost[i2, j2[better]] = c[better]
        link[i2, j2[better]] = (i, j)
        return bool(np.isfinite(c).any())

    for i in range(m):
        for j in np.flatnonzero(np.isfinite(cost[i, :n])):
            relax(i, j, m, np.array([n]))  # the end, from (0, 0) the plain playback: a way always exists
            # Next anchors up to SNAP_WINDOW s ahead, or further until one is allowed: two
            # anchors that far apart, each within `reach` of its beat, always fit the limit,
            # so a stretch with no match does not cut the alignment short.
            for i2 in range(i + 1, m):
                lo, hi = np.searchsorted(b, [u[i2] - reach, u[i2] + reach])
                allowed = relax(i, j, i2, np.arange(max(lo, j + 1), min(hi, n)))
                if allowed and u[i2] - u[i] > SNAP_WINDOW:
                    break
    src, dst, (i, j) = [], [], (m, n)
    while (i, j) != (0, 0):
        src.append(u[i])
        dst.append(b[j])
        i, j = link[i, j]
    return np.array([0.0, *src[::-1]]), np.array([0.0, *dst[::-1]])


def accent_beats(sync: SyncPlan, motion_beats) -> np.ndarray:
    """The beats a synced motion hits: every music beat, every half beat (ratio 0.5) or
    every other beat (ratio 2), of the two phases the one nearer the motion's own beats."""
    from ..motion.beats import beat_align_score

    b = np.sort(np.asarray(sync.beats, dtype=np.float64))
    if sync.ratio < 1 and len(b) >= 2:
        return np.sort(np.concatenate([b, (b[1:] + b[:-1]) / 2]))
    if sync.ratio > 1:
        phases = [b[i::2] for i in range(2)]
        return max(phases, key=lambda g: beat_align_score(g, motion_beats, sigma=0.05) or 0.0)
    return b


def accent(motion: Motion, beats, depth: float, width: float = ACCENT_WIDTH) -> Motion:
    """The motion re-timed to ease into each of `beats` (seconds): the playback rate dips
    by `depth` (a Gaussian `width` beat intervals wide) around each beat and is raised
    between them so that the motion keeps its length; it fades to 1 over the first and
    last beat interval, so the ends keep their pose and their speed and chains meet."""
    from dataclasses import replace

    beats = np.sort(np.asarray(beats, dtype=np.float64))
    n = motion.num_frames
    if depth <= 0 or n < 3 or len(beats) < 2:
        return motion
    tau = np.arange(n) / motion.fps
    interval = float(np.median(np.diff(beats)))
    if not interval > 0:
        return motion
    k = np.clip(np.searchsorted(beats, tau), 1, len(beats) - 1)
    nearest = np.minimum(np.abs(tau - beats[k - 1]), np.abs(tau - beats[k]))  # O(frames): long songs too
    dip = np.exp(-0.5 * (nearest / (width * interval)) ** 2)
    envelope = np.clip(np.minimum(tau, tau[-1] - tau) / interval, 0.0, 1.0)
    if envelope.sum() <= 0:
        return motion
    mean = float((envelope * dip).sum() / envelope.sum())
    rate = 1.0 - depth * envelope * (dip - mean)  # source seconds per output second; mean 1
    t = np.concatenate([[0.0], np.cumsum((rate[1:] + rate[:-1]) / 2)]) / motion.fps
    t *= tau[-1] / t[-1]  # the sum's rounding: the last frame stays the last
    trans, poses = motion.sample_at(t)
    contacts = None
    if motion.contacts is not None:
        from ..motion.contacts import resample_contacts

        contacts = resample_contacts(motion.contacts, motion.fps, t)
    return replace(motion, trans=trans, poses=poses, tokens=None, segments=None, contacts=contacts)


def sync_span(motion: Motion, frames: int, sync: SyncPlan, accent_depth: float = 0.0) -> Motion:
    """A motion (the model's, at `sync.scale` times the output length) played back in
    `frames` frames, its kinematic beats moved onto the beats it should hit
    (`accent_beats`), then `accent`ed on them.

    A smooth warp changes the joint speed between its anchors and can flatten shallow
    speed minima, so warps of a few strengths (and the plain playback) are made and the
    one whose kinematic beats meet the music's beats best (the Beat Align Score) is kept."""
    from ..motion.beats import motion_bas, motion_beat_times
    from .time_warp import time_warp

    best = _resize(motion, frames)
    if motion.num_frames < 2 or frames < 2:
        return best
    duration = (frames - 1) / motion.fps
    speed = duration / ((motion.num_frames - 1) / motion.fps)  # output seconds per model second
    own = motion_beat_times(motion) * speed
    targets = accent_beats(sync, own)
    best_score = motion_bas(best, sync.beats)
    for max_stretch in MAX_STRETCHES:
        src, dst = snap(own, targets, duration, max_stretch=max_stretch)
        if len(src) > 2:  # some beat moved
            candidate = time_warp(motion, src / speed, dst, fps=motion.fps, smooth=True)
            score = motion_bas(candidate, sync.beats)
            if score > best_score:
                best, best_score = candidate, score
    if accent_depth > 0 and best.num_frames >= 3:
        best = accent(best, targets, accent_depth)
    return best


def _resize(motion: Motion, frames: int) -> Motion:
    """`frames` frames spanning the motion's duration (for spans too short to warp)."""
    from dataclasses import replace

    t = np.linspace(0.0, (motion.num_frames - 1) / motion.fps, max(frames, 1))
    trans, poses = motion.sample_at(t)
    return replace(motion, trans=trans, poses=poses, tokens=None, segments=None, contacts=None)


def apply(motion: Motion, spans: list[tuple[int, int, int, SyncPlan | None]],
          accent_depth: float = 0.0) -> Motion:
    """Sync the audio spans of a whole job's motion. spans: (first frame, end frame,
    output frames, plan) per segment in order, covering the motion; the other spans (text,
    unsynced audio: plan None) are played in their output frames, which a beat join
    (inference/chain.py) may have made a few more or fewer than they have."""
    from dataclasses import replace

    trans, poses = [], []
    for start, end, frames, sync in spans:
        piece = replace(motion, trans=motion.trans[start:end], poses=motion.poses[start:end],
                        tokens=None, segments=None, contacts=None)
        if sync is not None:
            piece = sync_span(piece, frames, sync, accent_depth)
        elif frames != end - start:
            piece = _resize(piece, frames)
        trans.append(piece.trans)
        poses.append(piece.poses)
    return replace(motion, trans=np.concatenate(trans), poses=np.concatenate(poses),
                   tokens=None, segments=None, contacts=None)
