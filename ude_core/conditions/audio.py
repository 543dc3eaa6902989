"""Music condition: the 438-number audio feature at 60 frames per second.

Bailando's music feature (Siyao et al., CVPR 2022), the 438 numbers UDE's audio branch
takes per frame: audio at 30720 Hz with hop 512 gives 60 frames/s, and each frame
concatenates, in this order (index 53 is the beat column)

    MFCC 20 | MFCC delta 20 | chroma_cqt 12 (harmonic part) |
    onset strength 1 (percussive part) | beat one-hot 1 | tempogram 384

Long songs are computed in chunks with margins that are trimmed again, so a
10-minute file stays within a few hundred MB while matching the one-shot
computation. The parts that need the whole song (dB reference level, tuning,
tempo, beat tracking) are done on small whole-song arrays gathered from the chunks.

The numbers are librosa's (the model was trained on them), computed by our own numpy
code in audio_dsp without librosa or numba: no compile step on the first run. One
departure: the tempo the beats are tracked at is checked against its 2:3, 3:4, 4:3 and
3:2 relatives (`metrical_tempo`), where librosa's prior alone often picks a wrong one.
Decoding is libsndfile's (soundfile: wav, flac, ogg, mp3 and more) with soxr resampling;
only formats libsndfile lacks go through librosa/audioread, when installed.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from ..errors import UDEError

SAMPLE_RATE = 30720
HOP_LENGTH = 512
AUDIO_FPS = SAMPLE_RATE // HOP_LENGTH  # 60
AUDIO_DIM = 438
MOTION_FPS = 20
FRAMES_PER_TOKEN = 4  # motion frames per motion token
AUDIO_FRAMES_PER_MOTION_FRAME = AUDIO_FPS // MOTION_FPS  # 3
AUDIO_FRAMES_PER_TOKEN = AUDIO_FRAMES_PER_MOTION_FRAME * FRAMES_PER_TOKEN  # 12
MIN_SECONDS = FRAMES_PER_TOKEN / MOTION_FPS  # one motion token: 0.2 s

# Column layout of a feature frame.
MFCC_COLUMNS = slice(0, 20)
MFCC_DELTA_COLUMNS = slice(20, 40)
CHROMA_COLUMNS = slice(40, 52)
ONSET_COLUMN = 52
BEAT_COLUMN = 53
TEMPOGRAM_COLUMNS = slice(54, 438)

TEMPOGRAM_WIN = 384  # librosa's default autocorrelation window, in frames
TEMPO_WIN = 8 * AUDIO_FPS  # librosa.feature.tempo's 8 s window (ac_size=8.0), in frames

# An `end` this far past the file's end is taken as "to the end": strip lengths
# computed from scene frames overshoot by a fraction of a frame.
END_TOLERANCE = 0.05
# A longer range is surely a mistake, and its features alone would take gigabytes.
MAX_SECONDS = 30 * 60.0  # as job.MAX_SECONDS
_MIN_SAMPLES = int(MIN_SECONDS * SAMPLE_RATE) - 2  # resampling may round a sample or two off
_READ_BLOCK = 1 << 18  # input frames per read: bounded memory for any file length


# --- loading -------------------------------------------------------------------------------

def load_audio(path: str | os.PathLike, start: float | None = None,
               end: float | None = None) -> np.ndarray:
    """Mono float32 samples at 30720 Hz of `path` between `start` and `end` seconds.

    Only the requested range is decoded (soundfile seeks), channels are averaged and
    the signal is resampled in a stream, so memory follows the range, not the file.
    """
    path = Path(path)
    if not path.exists():
        raise UDEError(f"audio file not found: {path}")
    if path.is_dir():
        raise UDEError(f"{path} is a folder, not an audio file")
    if path.stat().st_size == 0:
        raise UDEError(f"audio file {path} is empty")

    import soundfile as sf

    try:
        f = sf.SoundFile(str(path))
    except Exception as e:  # libsndfile cannot open it: try librosa's other decoders
        return _load_fallback(path, start, end, e)
    with f:
        sr, total = f.samplerate, f.frames
        if total <= 0 or sr <= 0:
            raise UDEError(f"audio file {path} contains no samples")
        first, last = _frame_range(path, start, end, total, sr)
        try:
            if first and f.seekable():
                f.seek(first)
            elif first:  # a stream that cannot seek: read past the head
                skip = first
                while skip > 0 and (got := len(f.read(min(_READ_BLOCK, skip)))):
                    skip -= got
            samples = _read_resampled(f, last - first, sr, path)
        except UDEError:
            raise
        except Exception as e:
            raise UDEError(f"cannot read audio file {path}: {_one_line(e)}") from None
    return _check_samples(samples, path)


def audio_duration(path: str | os.PathLike) -> float | None:
    """Seconds of audio in a file, or None where libsndfile cannot read it (the other
    decoders would have to decode the whole file to tell)."""
    import soundfile as sf

    try:
        info = sf.info(str(path))
    except Exception:  # noqa: BLE001  any file libsndfile cannot open: not known here
        return None
    return info.frames / info.samplerate if info.frames > 0 and info.samplerate > 0 else None


def _frame_range(path: Path, start, end, total: int, sr: int) -> tuple[int, int]:
    duration = total / sr
    start = 0.0 if start is None else float(start)
    end = duration if end is None else float(end)
    if not (np.isfinite(start) and np.isfinite(end)):
        raise UDEError(f"{path}: start and end must be finite numbers of seconds")
    if duration < MIN_SECONDS:
        raise UDEError(f"audio file {path} is {duration:.3f} s long, shorter than one motion "
                       f"token ({MIN_SECONDS:.1f} s)")
    if start < 0:
        raise UDEError(f"{path}: start {start:g} s is negative")
    if start >= duration:
        raise UDEError(f"{path}: start {start:g} s is past the end of the file "
                       f"(duration {duration:.2f} s)")
    if end > duration + END_TOLERANCE:
        raise UDEError(f"{path}: end {end:g} s is past the end of the file "
                       f"(duration {duration:.2f} s)")
    end = min(end, duration)
    if end <= start:
        raise UDEError(f"{path}: end {end:g} s must be after start {start:g} s")
    if end - start > MAX_SECONDS:
        raise UDEError(f"{path}: the range {start:g}-{end:g} s is {end - start:.0f} s, more than the "
                       f"limit of {MAX_SECONDS:.0f} s; choose a start and end")
    if end - start < MIN_SECONDS - 1e-9:
        raise UDEError(f"{path}: the range {start:g}-{end:g} s is {end - start:.3f} s, shorter "
                       f"than one motion token ({MIN_SECONDS:.1f} s)")
    return int(round(start * sr)), min(total, int(round(end * sr)))


def _read_resampled(f, count: int, sr: int, path: Path) -> np.ndarray:
    import soxr

    stream = None if sr == SAMPLE_RATE else soxr.ResampleStream(
        sr, SAMPLE_RATE, 1, dtype="float32", quality="HQ")  # librosa's default (soxr_hq)
    # One preallocated buffer: a list of blocks joined at the end would double the peak.
    out = np.empty(int(np.ceil(count * SAMPLE_RATE / sr)) + 16, np.float32)
    filled, left = 0, count
    while left > 0:
        block = f.read(min(_READ_BLOCK, left), dtype="float32", always_2d=True)
        if len(block) == 0:
            break  # the header promised more than the file holds: keep what is there
        left -= len(block)
        mono = block.mean(axis=1) if block.shape[1] > 1 else block[:, 0]
        if not np.isfinite(mono).all():
            raise UDEError(f"audio file {path} contains NaN or infinite samples")
        if stream is not None:
            mono = stream.resample_chunk(mono, last=left <= 0)
        filled = _append(out, filled, mono)
    if stream is not None and left > 0:
        filled = _append(out, filled, stream.resample_chunk(np.zeros(0, np.float32), last=True))
    return out[:filled]


def _append(out: np.ndarray, filled: int, x: np.ndarray) -> int:
    n = min(len(x), len(out) - filled)
    out[filled:filled + n] = x[:n]
    return filled + n


def _load_fallback(path: Path, start, end, error: Exception) -> np.ndarray:
    """Formats libsndfile lacks (m4a, aac, ...) through librosa/audioread, when a backend exists."""
    import librosa

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            duration = librosa.get_duration(path=str(path))
            sr = 1000  # any rate: the range check only needs times
            first, last = _frame_range(path, start, end, int(round(duration * sr)), sr)
            y, _ = librosa.load(str(path), sr=SAMPLE_RATE, mono=True, offset=first / sr,
                                duration=(last - first) / sr, dtype=np.float32)
    except UDEError:
        raise
    except Exception:
        raise UDEError(f"cannot read audio file {path}: {_one_line(error)}") from None
    return _check_samples(y, path)


def _check_samples(y: np.ndarray, path: Path) -> np.ndarray:
    y = np.ascontiguousarray(y, dtype=np.float32)
    if len(y) == 0:
        raise UDEError(f"audio file {path} contains no samples")
    if not np.isfinite(y).all():
        raise UDEError(f"audio file {path} contains NaN or infinite samples")
    if len(y) < _MIN_SAMPLES:
        raise UDEError(f"audio file {path} holds only {len(y) / SAMPLE_RATE:.3f} s of samples, "
                       f"shorter than one motion token ({MIN_SECONDS:.1f} s)")
    return y


def _one_line(e: Exception) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text[:200]


def is_silent(samples: np.ndarray, threshold_db: float = -60.0) -> bool:
    """True when no sample reaches `threshold_db` dB below full scale."""
    y = np.asarray(samples)
    return y.size == 0 or float(np.max(np.abs(y))) < 10.0 ** (threshold_db / 20.0)


# --- features ------------------------------------------------------------------------------

def features_from_file(path: str | os.PathLike, start: float | None = None,
                       end: float | None = None, refuse_silence: bool = False) -> np.ndarray:
    """`audio_features(load_audio(path, start, end))`.

    `refuse_silence`: a range with no sound at all is a UDEError rather than features of
    silence, which a model trained on music follows with no particular motion.
    """
    samples = load_audio(path, start, end)
    if refuse_silence and is_silent(samples):
        until = "its end" if end is None else f"{end:g} s"
        where = "" if start is None and end is None else f" from {start or 0:g} s to {until}"
        raise UDEError(f"audio file {path} is silent{where} (below -60 dB full scale): nothing to "
                       "move to; use a text segment such as 'a person stands still' for a pause")
    return audio_features(samples)


def audio_features(samples: np.ndarray, chunk_seconds: float = 30.0,
                   margin_seconds: float = 2.0) -> np.ndarray:
    """(N, 438) float32 features of mono 30720 Hz samples, N = 1 + len // 512.

    `chunk_seconds` bounds memory (shorter chunks cost more time: each builds the CQT
    filters again and computes its margins twice); each chunk is computed with
    `margin_seconds` of neighbouring audio on both sides and trimmed. The margin must cover what one frame
    depends on: HPSS's 31-frame median filter and STFT (about 0.35 s) plus the longest
    CQT filter (about 0.8 s to each side, at C1), so with 2 s chunking changes the
    result only by float rounding.
    """
    from . import audio_dsp as dsp

    y = np.ascontiguousarray(samples, dtype=np.float32)
    if y.ndim != 1:
        raise UDEError(f"audio samples must be mono (1-D), got shape {y.shape}")
    if len(y) == 0:
        raise UDEError("audio has no samples")
    if not np.isfinite(y).all():
        raise UDEError("audio contains NaN or infinite samples")
    if len(y) < _MIN_SAMPLES:
        raise UDEError(f"audio is {len(y) / SAMPLE_RATE:.3f} s long, shorter than one motion "
                       f"token ({MIN_SECONDS:.1f} s)")

    n = 1 + len(y) // HOP_LENGTH
    chunk = max(1, int(round(chunk_seconds * AUDIO_FPS)))
    margin = max(0, int(round(margin_seconds * AUDIO_FPS)))
    out = np.zeros((n, AUDIO_DIM), np.float32)
    mel_basis = dsp.mel_filters(SAMPLE_RATE)  # onset_strength's fmax 0.5 sr is the default too

    mel = np.zeros((128, n), np.float32)  # mel power of the mix (for MFCC)
    mel_perc = np.zeros((128, n), np.float32)  # mel power of the percussive part (onsets)
    harmonic = np.zeros_like(y)
    pitches, mags = [], []
    # Pass 1: everything frame-local, plus the harmonic signal for the CQT pass.
    for f0, f1, s0, s1, j0 in _chunks(n, len(y), chunk, margin):
        seg = y[s0:s1]
        core = slice(j0, j0 + f1 - f0)
        spec = dsp.stft(seg)
        mel[:, f0:f1] = mel_basis @ np.abs(spec[:, core]) ** 2
        h, p = dsp.hpss(seg, spec)
        del spec
        mel_perc[:, f0:f1] = mel_basis @ np.abs(dsp.stft(p)[:, core]) ** 2
        # estimate_tuning's piptrack is frame-local; its median threshold is global.
        pitch, mag = dsp.piptrack(np.abs(dsp.stft(h)[:, core]), SAMPLE_RATE, n_fft=2048)
        keep = pitch > 0
        pitches.append(pitch[keep])
        mags.append(mag[keep])
        c0, c1 = f0 * HOP_LENGTH, (len(y) if f1 == n else f1 * HOP_LENGTH)
        harmonic[c0:c1] = h[c0 - s0:c1 - s0]
        del seg, h, p, pitch, mag, keep

    mfcc = dsp.mfcc(dsp.power_to_db(mel, ref=mel.max()), n_mfcc=20)
    out[:, MFCC_COLUMNS] = mfcc.T
    out[:, MFCC_DELTA_COLUMNS] = dsp.delta(mfcc, width=3).T
    del mel, mfcc

    tuning = _tuning(np.concatenate(pitches), np.concatenate(mags))
    del pitches, mags
    # Pass 2: chroma of the harmonic part, with the whole song's tuning.
    for f0, f1, s0, s1, j0 in _chunks(n, len(y), chunk, margin):
        chroma = dsp.chroma_cqt(harmonic[s0:s1], SAMPLE_RATE, HOP_LENGTH, tuning=tuning)
        out[f0:f1, CHROMA_COLUMNS] = chroma[:, j0:j0 + f1 - f0].T
    del harmonic

    onset = dsp.onset_strength(dsp.power_to_db(mel_perc)).astype(np.float32)
    del mel_perc
    onset = onset[:n]
    out[:, ONSET_COLUMN] = onset

    out[:, TEMPOGRAM_COLUMNS] = tempogram(onset, TEMPOGRAM_WIN, chunk * 4)
    if onset.any():
        # beat_track's own tempo estimate, from the chunked 8 s tempogram's mean.
        tempo_mean = tempogram(onset, TEMPO_WIN, chunk * 4).mean(axis=0, dtype=np.float64)
        bpm = dsp.tempo(tempo_mean.astype(np.float32), SAMPLE_RATE, HOP_LENGTH)
        bpm = metrical_tempo(tempo_mean, bpm)
        beats = dsp.beat_track(onset, bpm, SAMPLE_RATE / HOP_LENGTH)
        out[beats[beats < n], BEAT_COLUMN] = 1.0

    # Silence and degenerate inputs must still give usable numbers.
    np.nan_to_num(out, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    return out


def metrical_tempo(tg_mean: np.ndarray, bpm: float) -> float:
    """Of `bpm` (librosa's choice on the mean tempogram `tg_mean`, indexed by lag in
    frames) and its 2:3, 3:4, 4:3 and 3:2 relatives, each moved to the tempogram's peak
    within two frames, the tempo with the best metrical score: the autocorrelation at
    its lag plus half of it at twice and at half the lag.

    librosa's pick is the largest autocorrelation under a prior around 120 BPM. With
    a busy hi-hat every quarter of a beat (half-time grooves, four on the floor) the
    autocorrelation is nearly as high at 3/4 or 3/2 of the beat, and the prior then
    often wins for a tempo that is no beat of the song: 124 for a 92 BPM groove. A real
    beat also repeats at its double and its half (the bar, the eighth notes), a 3:4
    relative's do not. Octaves (2:1) are left as librosa chose them: beat sync and
    the measures take the motion's pace at the tempo, its half or its double alike.
    """
    frame_rate = SAMPLE_RATE / HOP_LENGTH
    a = np.asarray(tg_mean, dtype=np.float64)

    def at(lag: float) -> float:
        i = int(round(lag))
        return float(a[max(i - 1, 1):i + 2].max()) if 1 <= i < len(a) - 1 else 0.0

    def score(lag: float) -> float:
        return at(lag) + 0.5 * at(2 * lag) + 0.5 * at(lag / 2)

    if not bpm > 0:
        return bpm
    lag0 = 60.0 * frame_rate / bpm
    best, best_score = bpm, score(lag0)
    for ratio in (2 / 3, 3 / 4, 4 / 3, 3 / 2):
        i = int(round(lag0 / ratio))
        if not 2 <= i < len(a) - 2:
            continue
        peak = i - 2 + int(np.argmax(a[i - 2:i + 3]))
        if score(peak) > best_score:
            best, best_score = 60.0 * frame_rate / peak, score(peak)
    return float(best)


def tempogram(onset: np.ndarray, win_length: int = TEMPOGRAM_WIN,
              chunk: int = 4 * 60 * AUDIO_FPS) -> np.ndarray:
    """(N, win_length) librosa tempogram of a 60 fps onset envelope. It is frame-local,
    so it is computed in chunks (with 8 s of margin) in bounded memory for any length."""
    from .audio_dsp import tempogram as frame_tempogram

    n = len(onset)
    out = np.zeros((n, win_length), np.float32)
    for f0, f1, a, b, j0 in _chunks(n, n, chunk, TEMPO_WIN, hop=1):
        tg = frame_tempogram(np.ascontiguousarray(onset[a:b]), win_length)
        out[f0:f1] = tg[:, j0:j0 + f1 - f0].T
    return out


def _hpss(y: np.ndarray, kernel: int = 31) -> tuple[np.ndarray, np.ndarray]:
    """librosa.effects.hpss(y) with its defaults, bit for bit (audio_dsp.hpss)."""
    from .audio_dsp import hpss

    return hpss(y, kernel=kernel)


def _chunks(n: int, length: int, chunk: int, margin: int, hop: int = HOP_LENGTH):
    """Yield (f0, f1, s0, s1, j0): core frames [f0, f1), the sample range [s0, s1) to
    compute on, and the index of frame f0 inside that range's frames. The chunks are of
    equal size, within 1.5 x `chunk` (a 30.01 s song is one chunk, not 30 s and a sliver
    that costs a whole CQT filter bank of its own)."""
    chunk = -(-n // max(1, round(n / chunk)))
    for f0 in range(0, n, chunk):
        f1 = min(n, f0 + chunk)
        s0 = max(0, f0 - margin) * hop
        s1 = min(length, (f1 + margin) * hop)
        yield f0, f1, s0, s1, f0 - s0 // hop


def _tuning(pitches: np.ndarray, mags: np.ndarray) -> float:
    """librosa.estimate_tuning(y=harmonic, bins_per_octave=36) from gathered peaks: the
    pitch_tuning of the peaks at least as strong as their median."""
    from .audio_dsp import pitch_tuning

    if pitches.size == 0:
        return 0.0
    selected = pitches[mags >= np.median(mags)]
    return pitch_tuning(selected, resolution=0.01, bins_per_octave=36)


# --- beats and frame rates -----------------------------------------------------------------

def music_beats(features: np.ndarray) -> np.ndarray:
    """Audio-frame indices (60 fps) of the beats marked in column 53."""
    return np.flatnonzero(np.asarray(features)[:, BEAT_COLUMN] > 0.5)


def audio_to_motion_frames(frames, motion_fps: float = MOTION_FPS):
    """Nearest motion frame (at `motion_fps`) of audio frame indices (60 fps)."""
    return np.rint(np.asarray(frames) * (motion_fps / AUDIO_FPS)).astype(np.int64)


def motion_to_audio_frames(frames, motion_fps: float = MOTION_FPS):
    """Audio frame (60 fps) at the time of motion frame indices (at `motion_fps`)."""
    return np.rint(np.asarray(frames) * (AUDIO_FPS / motion_fps)).astype(np.int64)
