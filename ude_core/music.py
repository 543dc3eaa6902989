"""Music for the audio branch: a small seeded synthesizer, beat alignment and pairing.

No music comes with the motion data (shared/data/README.md), so the project makes
its own: `synthesize` renders drums, a bass line, chords and a melody in one of a few
feels (four-on-the-floor, backbeat rock, half-time, waltz 3/4, swing) at a tempo of
70-180 BPM, with the beat and downbeat times known exactly because it placed them.

A dance clip is then paired with such music by warping the motion in time so that its
kinematic beats land on the music's beats (`beat_warp`): the music tempo is chosen
near the motion's own tempo (or half / double it), the motion is stretched as a whole
to that tempo, and each kinematic beat is pulled onto the nearest music beat by a time
warp through those anchors (`time_warp`; poses resampled with slerp). A purely
piecewise-linear warp puts a kink in the playback rate at every anchor, i.e. exactly at
a minimum of the joint speed, and the step in speed moves that minimum away (measured:
it lowered the Beat Align Score below the tempo-only stretch); the default warp keeps
the rate flat at the anchors and eases between them. Where the tempo-only stretch
still aligns better (steady walks, whose speed minima are shallow), `pair_with_music`
keeps that one.

The Beat Align Score (`metrics.beat_align_score`, REFERENCE §3) measures how well it worked.
It is defined on 60 fps frames as in AIST++ / Bailando: motion beats are the local
minima of the mean joint speed smoothed with a Gaussian of sigma 5 frames, and the
score is the mean over music beats of exp(-d^2 / (2 * 3^2)), d the distance in frames
to the nearest motion beat. `motion_bas` computes it for a 20 fps Motion (its joints
are linearly upsampled to 60 fps first) against music beat times in seconds; the
evaluation module is meant to reuse these functions.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .errors import UDEError
from .motion import Motion

SAMPLE_RATE = 30720
BPM_RANGE = (70.0, 180.0)
EVAL_FPS = 60  # frame rate of the Beat Align Score (AIST++ protocol)


# --- the synthesizer -------------------------------------------------------------------

@dataclass(frozen=True)
class Genre:
    meter: int  # beats per bar
    sub: int  # grid steps per beat (4: sixteenths, 3: triplets)
    swing: float  # delay of the off-beat eighth, as a fraction of the beat (0 = straight)
    bpm: tuple[float, float]  # tempo range used when none is asked for
    kick: tuple[int, ...]  # grid steps in a bar
    snare: tuple[int, ...]
    hat: tuple[int, ...]
    open_hat: tuple[int, ...] = ()
    ride: tuple[int, ...] = ()
    bass: tuple[int, ...] = ()  # steps where the bass plays
    comp: tuple[int, ...] = ()  # steps where chord stabs play (plus a pad if `pad`)
    pad: bool = False


def _steps(*beat_positions, sub=4):
    return tuple(int(round(b * sub)) for b in beat_positions)


GENRES: dict[str, Genre] = {
    # Kick on every beat, clap on 2 and 4, open hats on the off-beats, bass on the "and".
    "four_on_the_floor": Genre(4, 4, 0.0, (112, 132), _steps(0, 1, 2, 3), _steps(1, 3),
                               _steps(0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3.25, 3.75),
                               _steps(0.5, 1.5, 2.5, 3.5), (), _steps(0.5, 1.5, 2.5, 3.5),
                               _steps(0.5, 2.5), True),
    # Kick on 1 and 3 (and the "and" of 3), snare on 2 and 4, eighth hats, eighth bass.
    "backbeat_rock": Genre(4, 4, 0.0, (90, 160), _steps(0, 2, 2.5), _steps(1, 3),
                           _steps(0, 0.5, 1, 1.5, 2, 2.5, 3, 3.5), (), (),
                           _steps(0, 0.5, 1, 1.5, 2, 2.5, 3, 3.5), _steps(0, 2), False),
    # The snare only on 3: the bar feels half as fast as the beat.
    "half_time": Genre(4, 4, 0.0, (70, 100), _steps(0, 1.75, 2.5), _steps(2),
                       _steps(*[i / 4 for i in range(16)]), _steps(3.5), (),
                       _steps(0, 1.75, 2.5), (), True),
    # Oom-pah-pah: bass on 1, chord stabs on 2 and 3.
    "waltz": Genre(3, 4, 0.0, (84, 180), _steps(0), _steps(), _steps(1, 2), (), (),
                   _steps(0), _steps(1, 2), True),
    # Ride "ding, ding-a ding", hi-hat foot on 2 and 4, walking bass, comping on 2 and 4.
    "swing": Genre(4, 3, 1 / 3, (100, 180), _steps(0, sub=3), _steps(), _steps(1, 3, sub=3), (),
                   _steps(0, 1, 1 + 2 / 3, 2, 3, 3 + 2 / 3, sub=3), _steps(0, 1, 2, 3, sub=3),
                   _steps(1, 3, 3 + 2 / 3, sub=3), False),
}

_MAJOR = (0, 2, 4, 5, 7, 9, 11)
_MINOR = (0, 2, 3, 5, 7, 8, 10)
# Chord roots as scale degrees (0-based), one chord per bar.
_PROGRESSIONS = {
    "major": ((0, 4, 5, 3), (0, 3, 4, 0), (1, 4, 0, 0), (0, 5, 3, 4), (0, 3, 0, 4)),
    "minor": ((0, 5, 2, 6), (0, 3, 4, 0), (0, 6, 5, 4), (0, 3, 6, 2)),
}


@dataclass
class Music:
    samples: np.ndarray  # (N,) float32 mono at SAMPLE_RATE
    bpm: float
    genre: str
    meter: int
    beats: np.ndarray  # beat times in seconds, within the clip
    downbeats: np.ndarray  # the first beat of each bar, seconds
    key: str
    seed: int
    sample_rate: int = SAMPLE_RATE

    @property
    def seconds(self) -> float:
        return len(self.samples) / self.sample_rate


def beat_grid(seconds: float, bpm: float, offset: float = 0.0, meter: int = 4):
    """Beat and downbeat times in [0, seconds) of a steady tempo whose beats fall on
    offset + k * 60 / bpm, beat k = 0 being a downbeat."""
    period = 60.0 / bpm
    k0 = int(np.ceil(-offset / period - 1e-9))
    k = np.arange(k0, int(np.floor((seconds - offset) / period - 1e-9)) + 1)
    times = offset + k * period
    keep = (times >= 0) & (times < seconds)
    return times[keep], times[keep & (k % meter == 0)]


def synthesize(seconds: float, *, bpm: float | None = None, genre: str | None = None,
               seed: int = 0, offset: float = 0.0) -> Music:
    """Render `seconds` of music; the same arguments always give the same samples.

    bpm: 70-180 (default: drawn from the genre's usual range); genre: one of GENRES
    (default: drawn); offset: time of a downbeat (beats fall on offset + k * 60 / bpm,
    also before it when offset > 0).
    """
    if not (np.isfinite(seconds) and seconds > 0):
        raise UDEError(f"music length must be a positive number of seconds, got {seconds}")
    if seconds > 3600:
        raise UDEError(f"{seconds:.0f} s of music is more than the limit of one hour")
    rng = np.random.default_rng(seed)
    if genre is None:
        genre = sorted(GENRES)[int(rng.integers(len(GENRES)))]
    if genre not in GENRES:
        raise UDEError(f"unknown genre {genre!r} (known: {', '.join(sorted(GENRES))})")
    g = GENRES[genre]
    if bpm is None:
        bpm = float(rng.uniform(*g.bpm))
    if not (BPM_RANGE[0] - 1e-6 <= bpm <= BPM_RANGE[1] + 1e-6):
        raise UDEError(f"tempo {bpm:g} BPM is outside {BPM_RANGE[0]:g}-{BPM_RANGE[1]:g}")
    period = 60.0 / bpm
    minor = bool(rng.random() < 0.4)
    scale = _MINOR if minor else _MAJOR
    tonic = int(rng.integers(36, 48))  # bass register
    progs = _PROGRESSIONS["minor" if minor else "major"]
    prog = progs[int(rng.integers(len(progs)))]
    voices = _Voices(rng)

    # Render from the first bar that starts at or before 0 to one bar past the end.
    bar = g.meter * period
    first_bar = int(np.floor(-offset / bar))
    last_bar = int(np.ceil((seconds - offset) / bar))
    t0 = offset + first_bar * bar
    tail = 2.0
    buf = np.zeros(int(np.ceil((seconds - t0 + tail) * SAMPLE_RATE)) + 1, np.float64)

    def at(bar_index, step):  # time of a grid step, swing applied, relative to t0
        beat, frac = divmod(step, g.sub)
        pos = frac / g.sub  # on a triplet grid (sub 3) the swung eighth is the third triplet
        if g.swing and g.sub == 4 and frac == 2:
            pos = 0.5 + g.swing / 2
        return (bar_index - first_bar) * bar + (beat + pos) * period

    def chord_notes(bar_index, octave=0, seventh=False):
        degree = prog[bar_index % len(prog)]
        idx = [degree, degree + 2, degree + 4] + ([degree + 6] if seventh else [])
        return [tonic + 12 * (i // 7) + scale[i % 7] + 12 * octave for i in idx]

    melody_note = tonic + 24 + scale[int(rng.integers(0, 5))]
    lead = voices.lead_kind()
    for b in range(first_bar, last_bar + 1):
        chord = chord_notes(b, seventh=genre == "swing")
        # Drums. Beats carry the loudest hits so an onset detector finds the grid.
        for s in g.kick:
            voices.add(buf, at(b, s), voices.kick(1.0 if s % g.sub == 0 else 0.7))
        for s in g.snare:
            voices.add(buf, at(b, s), voices.snare(0.8))
        for s in g.hat:
            voices.add(buf, at(b, s), voices.hat(0.25 if s % g.sub else 0.35, open_=False))
        for s in g.open_hat:
            voices.add(buf, at(b, s), voices.hat(0.22, open_=True))
        for s in g.ride:
            voices.add(buf, at(b, s), voices.ride(0.18 if s % g.sub == 0 else 0.12))
        if genre == "waltz":  # a soft downbeat crash keeps 3/4 audible without a snare
            voices.add(buf, at(b, 0), voices.hat(0.15, open_=True))
        # Bass: roots, fifths, and in swing a walk through the chord to the next root.
        nxt = chord_notes(b + 1)[0]
        for i, s in enumerate(g.bass):
            if genre == "swing":
                walk = [chord[0], chord[1], chord[2], nxt - 1 if rng.random() < 0.5 else nxt + 2]
                note = walk[i % 4] - 12 * (walk[i % 4] >= tonic + 12)
            else:
                note = chord[0] if (i % 4 != 3 or rng.random() < 0.6) else chord[0] + 7
            dur = period * (0.9 if genre in ("swing", "waltz") else 0.45)
            voices.add(buf, at(b, s), voices.bass(_hz(note), dur, 0.55))
        # Chords: a sustained pad and/or short stabs, an octave above the bass.
        if g.pad:
            for n in chord_notes(b, octave=1):
                voices.add(buf, at(b, 0), voices.pad(_hz(n), bar * 0.98, 0.09))
        for s in g.comp:
            for n in chord_notes(b, octave=1, seventh=genre == "swing"):
                voices.add(buf, at(b, s), voices.stab(_hz(n), period * 0.5, 0.1))
        # Melody: a random walk on the scale that prefers chord tones on beats.
        for beat in range(g.meter):
            pattern = _RHYTHMS[int(rng.integers(len(_RHYTHMS)))]
            for pos, length in pattern:
                if rng.random() < 0.15:
                    continue  # rests keep it from sounding like an exercise
                step = beat * g.sub + int(round(pos * g.sub))
                melody_note = _next_melody_note(rng, melody_note, scale, tonic,
                                                chord if pos == 0 else None)
                voices.add(buf, at(b, step), lead(_hz(melody_note), length * period, 0.16))

    start = int(round(-t0 * SAMPLE_RATE))
    out = buf[start:start + int(round(seconds * SAMPLE_RATE))]
    peak = np.max(np.abs(out)) if out.size else 0.0
    if peak > 0:
        out = np.tanh(1.2 * out / peak) / np.tanh(1.2) * 0.8
    beats, downbeats = beat_grid(seconds, bpm, offset, g.meter)
    key = ("C C# D D# E F F# G G# A A# B".split()[tonic % 12]) + (" minor" if minor else " major")
    return Music(out.astype(np.float32), float(bpm), genre, g.meter, beats, downbeats, key, int(seed))


# (position in the beat, length in beats)
_RHYTHMS = (((0.0, 1.0),), ((0.0, 0.5), (0.5, 0.5)), ((0.0, 0.75), (0.75, 0.25)),
            ((0.5, 0.5),), ((0.0, 0.5),), ((0.0, 0.25), (0.25, 0.25), (0.5, 0.5)))


def _hz(midi: float) -> float:
    return 440.0 * 2.0 ** ((midi - 69) / 12.0)


def _next_melody_note(rng, note, scale, tonic, chord):
    base = tonic + 24
    pitches = [base + 12 * o + s for o in (-1, 0, 1) for s in scale]
    pitches = [p for p in pitches if base - 3 <= p <= base + 17]
    if chord is not None:  # strong beat: a chord tone near the last note
        tones = [p for p in pitches if any((p - c) % 12 == 0 for c in chord)]
        return min(tones, key=lambda p: abs(p - note) + rng.random() * 4)
    i = int(np.argmin([abs(p - note) for p in pitches]))
    step = int(rng.choice([-2, -1, -1, 1, 1, 2, 0]))
    return pitches[int(np.clip(i + step, 0, len(pitches) - 1))]


class _Voices:
    """Simple drum and instrument voices; each returns samples to add at a time."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.sr = SAMPLE_RATE
        self.kick_pitch = float(rng.uniform(45, 60))
        self.snare_tone = float(rng.uniform(170, 230))
        self.fm_ratio = float(rng.choice([1.0, 2.0, 3.0]))
        self.pad_bright = float(rng.uniform(1.2, 2.2))

    def _t(self, seconds):
        return np.arange(int(seconds * self.sr)) / self.sr

    def add(self, buf, time, x):
        i = int(round(time * self.sr))
        if i < 0:
            x, i = x[-i:], 0
        n = min(len(x), len(buf) - i)
        if n > 0:
            buf[i:i + n] += x[:n]

    def _noise(self, n):
        return self.rng.standard_normal(n)

    def kick(self, vel):
        t = self._t(0.4)
        f = self.kick_pitch + 110 * np.exp(-t / 0.03)
        body = np.sin(2 * np.pi * np.cumsum(f) / self.sr) * np.exp(-t / 0.18)
        click = self._noise(len(t)) * np.exp(-t / 0.003) * 0.3
        return vel * (body + click)

    def snare(self, vel):
        t = self._t(0.25)
        noise = np.diff(self._noise(len(t) + 1)) * 0.5  # a first difference: brighter noise
        tone = np.sin(2 * np.pi * self.snare_tone * t) * np.exp(-t / 0.04)
        return vel * (noise * np.exp(-t / 0.07) + 0.6 * tone)

    def hat(self, vel, open_=False):
        t = self._t(0.35 if open_ else 0.06)
        noise = np.diff(self._noise(len(t) + 2), 2) * 0.3  # second difference: hiss
        return vel * noise * np.exp(-t / (0.12 if open_ else 0.015))

    def ride(self, vel):
        t = self._t(0.8)
        partials = sum(np.sin(2 * np.pi * f * t + p) for f, p in ((3150, 0.0), (4470, 1.0), (5910, 2.0)))
        return vel * (partials / 3 + 0.2 * np.diff(self._noise(len(t) + 1))) * np.exp(-t / 0.35)

    def bass(self, f, dur, vel):
        t = self._t(dur + 0.05)
        index = 1.5 * np.exp(-t / 0.1) + 0.3
        x = np.sin(2 * np.pi * f * t + index * np.sin(2 * np.pi * f * t))
        return vel * x * _adsr(t, 0.005, dur, 0.05)

    def pad(self, f, dur, vel):
        t = self._t(dur + 0.2)
        x = sum(np.sin(2 * np.pi * f * k * (1 + d) * t) / k ** self.pad_bright
                for k in range(1, 7) for d in (-0.003, 0.003))
        return vel * x * _adsr(t, 0.08, dur, 0.2)

    def stab(self, f, dur, vel):
        t = self._t(dur + 0.05)
        x = sum(np.sin(2 * np.pi * f * k * t) * np.exp(-t * k / 0.25) / k for k in range(1, 6))
        return vel * x * _adsr(t, 0.003, dur, 0.05)

    def lead_kind(self):
        kind = int(self.rng.integers(2))
        return self.fm_lead if kind == 0 else self.additive_lead

    def fm_lead(self, f, dur, vel):  # FM: a bell / electric piano
        t = self._t(dur + 0.1)
        index = 2.5 * np.exp(-t / 0.25)
        x = np.sin(2 * np.pi * f * t + index * np.sin(2 * np.pi * f * self.fm_ratio * t))
        return vel * x * _adsr(t, 0.004, dur, 0.1) * np.exp(-t / 0.8)

    def additive_lead(self, f, dur, vel):  # additive: an organ-like tone with vibrato
        t = self._t(dur + 0.1)
        vib = 1 + 0.004 * np.sin(2 * np.pi * 5.5 * t)
        x = sum(np.sin(2 * np.pi * f * k * vib * t) * a for k, a in ((1, 1.0), (2, 0.5), (3, 0.3), (4, 0.15)))
        return vel * x / 1.9 * _adsr(t, 0.02, dur, 0.1)


def _adsr(t, attack, hold, release):
    """Linear attack, hold until `hold` seconds, linear release."""
    env = np.minimum(t / attack, 1.0)
    return env * np.clip(1.0 - (t - hold) / release, 0.0, 1.0)


# --- beats and the Beat Align Score ----------------------------------------------------

def motion_beat_times(motion: Motion) -> np.ndarray:
    """Kinematic beat times in seconds, found on 60 fps joints (the BAS protocol)."""
    from .metrics import motion_beats, resample_joints

    return motion_beats(resample_joints(motion.joints(), motion.fps, EVAL_FPS)) / EVAL_FPS


def motion_bas(motion: Motion, music_beat_times) -> float:
    """Beat Align Score of `motion` against music beats given in seconds: the evaluation's
    `metrics.music_beat_align_score`, so the data build and `ude eval` report one number."""
    from .metrics import music_beat_align_score

    beats = np.asarray(music_beat_times, dtype=np.float64) * EVAL_FPS
    score = music_beat_align_score(motion.joints(), motion.fps, beats, music_fps=EVAL_FPS)
    return 0.0 if score is None else score


def natural_tempo(beat_times: np.ndarray) -> float | None:
    """The motion's own tempo in BPM: 60 / the median interval between its beats
    (None when it has fewer than three beats)."""
    beat_times = np.asarray(beat_times, dtype=np.float64)
    if len(beat_times) < 3:
        return None
    ibi = np.median(np.diff(beat_times))
    return float(60.0 / ibi) if ibi > 0 else None


# --- time warping -----------------------------------------------------------------------

def warp_map(src_times, dst_times, t, smooth: bool = True) -> np.ndarray:
    """The warp through the anchors (src_times[i] -> dst_times[i]) evaluated at source times t.

    smooth=False: piecewise linear. smooth=True: the same anchors with a continuous
    rate d(dst)/d(src) that is flat at every anchor: it eases (a half cosine) from the
    rate at one anchor (the mean slope of its two segments) to the next one's, plus a
    sin^2 bump that makes each segment end on its anchor. An anchor sits on a minimum
    of the joint speed; a kink in the rate there (the speed jumps by the ratio of the
    two slopes) would move that minimum away from it. Outside the anchors the rate is
    the overall one.
    """
    src = np.asarray(src_times, dtype=np.float64)
    dst = np.asarray(dst_times, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if not smooth:
        return np.interp(t, src, dst)
    slopes = np.diff(dst) / np.diff(src)
    rate = (dst[-1] - dst[0]) / (src[-1] - src[0])
    at = np.concatenate([[slopes[0]], (slopes[1:] + slopes[:-1]) / 2, [slopes[-1]]])  # per anchor
    i = np.clip(np.searchsorted(src, t, side="right") - 1, 0, len(src) - 2)
    length = src[i + 1] - src[i]
    x = np.clip(t - src[i], 0, length) / length  # 0..1 in the segment
    r0, r1 = at[i], at[i + 1]
    bump = 2 * slopes[i] - r0 - r1  # makes the segment's integral its length
    # integral of r0 + (r1 - r0) (1 - cos(pi x)) / 2 + bump sin^2(pi x) over [0, x] (times length)
    curved = dst[i] + length * (r0 * x + (r1 - r0) * (x - np.sin(np.pi * x) / np.pi) / 2
                                + bump * (x / 2 - np.sin(2 * np.pi * x) / (4 * np.pi)))
    low = np.minimum(np.minimum(r0, r1), r0 + bump * 0.5)  # a rate that nears zero: keep linear
    out = np.where(low > 0.2 * slopes[i], curved, dst[i] + slopes[i] * x * length)
    return np.where(t < src[0], dst[0] + (t - src[0]) * rate,
                    np.where(t > src[-1], dst[-1] + (t - src[-1]) * rate, out))


def time_warp(motion: Motion, src_times, dst_times, fps: float | None = None,
              smooth: bool = True) -> Motion:
    """Time warp through anchors: the pose at source time src_times[i] (seconds) is
    shown at dst_times[i]; both must increase strictly. The output starts at
    dst_times[0] (its time 0) and ends at dst_times[-1], sampled at `fps` (default the
    motion's); translation is interpolated linearly, rotations with slerp. Between
    anchors the warp is linear (smooth=False) or has a continuous rate (see warp_map)."""
    src = np.asarray(src_times, dtype=np.float64)
    dst = np.asarray(dst_times, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 1 or len(src) < 2:
        raise UDEError("time warp needs at least two matching anchor times")
    if np.any(np.diff(src) <= 0) or np.any(np.diff(dst) <= 0):
        raise UDEError("time warp anchors must increase strictly")
    fps = motion.fps if fps is None else float(fps)
    n = int(np.floor((dst[-1] - dst[0]) * fps + 1e-6)) + 1
    tau = dst[0] + np.arange(n) / fps
    if smooth:  # invert the monotone map on a fine grid of source times
        fine = np.linspace(src[0], src[-1], max(2, int((src[-1] - src[0]) * 1000) + 2))
        t = np.interp(tau, warp_map(src, dst, fine, smooth=True), fine)
    else:
        t = np.interp(tau, dst, src)
    trans, poses = motion.sample_at(t)
    contacts = None
    if motion.contacts is not None:
        from .contacts import resample_contacts

        contacts = resample_contacts(motion.contacts, motion.fps, t)
    return replace(motion, fps=fps, trans=trans, poses=poses, tokens=None, segments=None, contacts=contacts)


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


# --- pairing ----------------------------------------------------------------------------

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
    from .audio import AUDIO_FRAMES_PER_MOTION_FRAME, HOP_LENGTH, audio_features, music_beats
    from .audio import AUDIO_FPS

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
