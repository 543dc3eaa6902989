"""Synthetic music for the audio branch: drums, bass, chords and a melody, seeded.

No music comes with the motion data, so the project makes its own: `synthesize`
renders drums, a bass line, chords and a melody in one of a few feels
(four-on-the-floor, backbeat rock, half-time, waltz 3/4, swing) at a tempo of
70-180 BPM, with the beat and downbeat times known exactly because it placed them.
`music_pairs` warps dance onto it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ude_core.errors import UDEError

SAMPLE_RATE = 30720
BPM_RANGE = (70.0, 180.0)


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
