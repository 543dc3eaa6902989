"""The signal processing behind the 438-number audio feature, in numpy, scipy.fft and soxr.

The features were defined by librosa calls (Bailando's recipe) and the model is trained
on librosa's numbers, so every function here reproduces one librosa 0.11 function with
the arguments `audio.py` uses, to float rounding (tests/test_audio_features.py holds
them against librosa). librosa itself is not used at run time: its beat tracker, peak
picking, overlap-add and phasors are numba-compiled, and compiling them cost the first
`ude generate --audio` after installation tens of seconds (and every later run the
loading of numba and its cache, several seconds).

Choices made to stay equal to librosa:
  * transforms through scipy.fft, which keeps float32 in float32 as librosa's does;
    frames are windowed in float64 (librosa's windows are float64) and the spectra
    are stored as complex64, as librosa stores them;
  * windows are scipy's periodic Hann, written out (scipy.signal takes 2 s to import);
  * the CQT halves the sample rate octave by octave with soxr's "HQ" quality, librosa's
    default resampler, so its low octaves see the same samples.
"""

from __future__ import annotations

import numpy as np
from scipy import fft as _fft

_TINY32 = np.finfo(np.float32).tiny
_C1 = 440.0 * 2.0 ** ((24 - 69.0) / 12.0)  # note_to_hz("C1"), the lowest chroma_cqt bin


def hann(n: int) -> np.ndarray:
    """scipy.signal.get_window("hann", n): the periodic Hann window, float64, computed as
    scipy does (a cosine over n + 1 points, the last dropped) so that it is equal bit for bit."""
    w = np.zeros(n + 1)
    w += 0.5
    w += 0.5 * np.cos(np.linspace(-np.pi, np.pi, n + 1))
    return w[:n]


def _frames(y: np.ndarray, n_fft: int, hop: int) -> np.ndarray:
    """(n_frames, n_fft) view of centred frames: zero padding of n_fft // 2 on both sides,
    1 + len(y) // hop frames, as librosa.stft(center=True, pad_mode="constant")."""
    padded = np.pad(y, n_fft // 2)
    n = 1 + len(y) // hop
    return np.lib.stride_tricks.sliding_window_view(padded, n_fft)[::hop][:n]


def stft(y: np.ndarray, n_fft: int = 2048, hop: int = 512, window: np.ndarray | None = None,
         block: int = 512) -> np.ndarray:
    """librosa.stft(y, n_fft, hop): complex64 (1 + n_fft // 2, 1 + len(y) // hop)."""
    win = hann(n_fft) if window is None else window
    frames = _frames(np.asarray(y, np.float32), n_fft, hop)
    out = np.empty((len(frames), n_fft // 2 + 1), np.complex64)
    for a in range(0, len(frames), block):  # blocks: float64 temporaries stay small
        out[a:a + block] = _fft.rfft(frames[a:a + block] * win, axis=-1)
    return out.T


def istft(D: np.ndarray, length: int, n_fft: int = 2048, hop: int = 512) -> np.ndarray:
    """librosa.istft(D, n_fft, length=length), bit for bit, for hop = n_fft / k: windowed
    overlap-add divided by the summed squared window. float32 of `length` samples."""
    overlap = n_fft // hop
    assert overlap * hop == n_fft
    win = hann(n_fft)
    n = D.shape[1]
    frames = _fft.irfft(D, n=n_fft, axis=0).T * win  # (n, n_fft) float64
    # Frame k's j-th quarter lands on block k + j. librosa adds the frames one after the
    # other into float32, each sum rounded; adding quarter j = overlap-1 .. 0 in turn
    # gives every block its frames in that same order, hence the same roundings.
    acc = np.zeros((n + overlap - 1, hop), np.float32)
    env = np.zeros((n + overlap - 1, hop), np.float32)
    wsq = (win ** 2).reshape(overlap, hop)
    for j in range(overlap - 1, -1, -1):
        acc[j:j + n] = acc[j:j + n] + frames[:, j * hop:(j + 1) * hop]
        env[j:j + n] = env[j:j + n] + wsq[j]
    half = n_fft // 2
    y = np.zeros(length, np.float32)
    body = acc.ravel()[half:half + length]
    wss = env.ravel()[half:half + length]
    y[:len(body)] = body
    ok = wss > _TINY32
    y[:len(wss)][ok] /= wss[ok]
    return y


# --- mel spectrum, MFCC and delta ----------------------------------------------------------

_MEL_STEP = 200.0 / 3  # Hz per mel below 1 kHz
_MEL_1K = (1000.0 - 0.0) / _MEL_STEP  # 1 kHz in mels, computed as librosa does (not 15.0 exactly)
_MEL_LOGSTEP = np.log(6.4) / 27.0


def _hz_to_mel(f):
    """Slaney's mel scale (librosa htk=False): linear to 1 kHz, logarithmic above."""
    f = np.asarray(f, dtype=float)
    log = f >= 1000.0
    return np.where(log, _MEL_1K + np.log(np.where(log, f, 1.0) / 1000.0) / _MEL_LOGSTEP,
                    f / _MEL_STEP)


def _mel_to_hz(m):
    m = np.asarray(m, dtype=float)
    log = m >= _MEL_1K
    return np.where(log, 1000.0 * np.exp(_MEL_LOGSTEP * (m - _MEL_1K)), 0.0 + _MEL_STEP * m)


def mel_filters(sr: float, n_fft: int = 2048, n_mels: int = 128) -> np.ndarray:
    """librosa.filters.mel(sr=sr, n_fft=n_fft) (fmin 0, fmax sr/2, Slaney scale and area
    normalisation): float32 (n_mels, 1 + n_fft // 2) triangles."""
    fft_freqs = np.fft.rfftfreq(n_fft, 1.0 / sr)
    edges = _mel_to_hz(np.linspace(_hz_to_mel(0.0), _hz_to_mel(sr / 2.0), n_mels + 2))
    widths = np.diff(edges)
    ramps = edges[:, None] - fft_freqs[None, :]
    rising = -ramps[:-2] / widths[:-1, None]
    falling = ramps[2:] / widths[1:, None]
    weights = np.maximum(0, np.minimum(rising, falling)).astype(np.float32)
    weights *= (2.0 / (edges[2:] - edges[:-2]))[:, None]  # each triangle's area equal
    return weights


def power_to_db(S: np.ndarray, ref: float = 1.0, amin: float = 1e-10,
                top_db: float | None = 80.0) -> np.ndarray:
    """librosa.power_to_db: 10 log10(S / ref), floored at `top_db` below the peak."""
    db = 10.0 * np.log10(np.maximum(amin, S))
    db -= 10.0 * np.log10(np.maximum(amin, ref))
    if top_db is not None:
        db = np.maximum(db, db.max() - top_db)
    return db


def mfcc(S_db: np.ndarray, n_mfcc: int = 20) -> np.ndarray:
    """librosa.feature.mfcc(S=S_db, n_mfcc): the orthonormal DCT-II over mel bands."""
    return _fft.dct(S_db, axis=0, type=2, norm="ortho")[:n_mfcc]


def delta(x: np.ndarray, width: int = 9) -> np.ndarray:
    """librosa.feature.delta(x, width): scipy's Savitzky-Golay first derivative of a
    degree-1 fit over `width` frames along the last axis, mode "interp" (the first and
    last width // 2 frames take the slope of the line through the first, last window)."""
    n = x.shape[-1]
    if width < 3 or width % 2 != 1 or width > n:
        raise ValueError(f"delta width {width} must be odd, >= 3 and at most {n} frames")
    half = width // 2
    k = np.arange(-half, half + 1, dtype=float)
    coef = k / np.sum(k * k)  # least-squares slope of a line through `width` points
    xd = np.asarray(x, dtype=float)
    windows = np.lib.stride_tricks.sliding_window_view(xd, width, axis=-1)
    core = windows @ coef  # (..., n - 2 half): slope of the window centred on each frame
    out = np.empty(xd.shape)
    out[..., half:n - half] = core
    out[..., :half] = core[..., :1]
    out[..., n - half:] = core[..., -1:]
    return out.astype(x.dtype)


# --- harmonic / percussive separation ------------------------------------------------------

def magphase(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """librosa.magphase(D): |D| and D / |D| (phase 1 where |D| is 0), real and imaginary
    parts divided separately as librosa does (complex division of denormals gives NaN)."""
    mag = np.abs(D)
    zero = mag == 0
    safe = mag + zero
    phase = np.empty_like(D)
    phase.real = D.real / safe + zero
    phase.imag = D.imag / safe
    return mag, phase


def median_filter(x: np.ndarray, size: int, axis: int) -> np.ndarray:
    """scipy.ndimage.median_filter along one axis of a 2-D array (mode "reflect", which
    librosa.decompose.hpss uses), through the 1-D filter: rows padded with their own mirror
    images and laid end to end. The 2-D filter with a (1, size) footprint is ten times slower."""
    from scipy import ndimage

    r = size // 2
    rows = np.moveaxis(x, axis, -1)
    padded = np.ascontiguousarray(np.pad(rows, [(0, 0), (r, r)], mode="symmetric"))
    flat = ndimage.median_filter(padded.ravel(), size=size, mode="reflect")
    return np.moveaxis(flat.reshape(padded.shape)[:, r:-r], -1, axis)


def softmask(X: np.ndarray, X_ref: np.ndarray) -> np.ndarray:
    """librosa.util.softmask(X, X_ref, power=2, split_zeros=True): X^2 / (X^2 + X_ref^2),
    scaled by the larger of the two first so that it cannot overflow; 0.5 where both are 0."""
    Z = np.maximum(X, X_ref)
    bad = Z < np.finfo(Z.dtype).tiny
    Z[bad] = 1
    mask = (X / Z) ** 2
    ref = (X_ref / Z) ** 2
    good = ~bad
    mask[good] /= mask[good] + ref[good]
    mask[bad] = 0.5
    return mask


def hpss(y: np.ndarray, D: np.ndarray | None = None, kernel: int = 31,
         n_fft: int = 2048, hop: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """librosa.effects.hpss(y): harmonic and percussive signals by median-filter soft masks
    (Fitzgerald 2010). `D`: stft(y), when the caller has it already."""
    if D is None:
        D = stft(y, n_fft, hop)
    mag, phase = magphase(D)
    harm = median_filter(mag, kernel, axis=1)  # smooth in time: sustained partials
    perc = median_filter(mag, kernel, axis=0)  # smooth in frequency: broadband hits
    return tuple(istft((mag * m) * phase, len(y), n_fft, hop)
                 for m in (softmask(harm, perc), softmask(perc, harm)))


# --- tuning --------------------------------------------------------------------------------

def localmax(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """librosa.util.localmax: x[i] > x[i-1] and x[i] >= x[i+1]; never the first element,
    the last one when it exceeds its neighbour."""
    x = np.moveaxis(x, axis, -1)
    out = np.zeros(x.shape, bool)
    out[..., 1:-1] = (x[..., 1:-1] > x[..., :-2]) & (x[..., 1:-1] >= x[..., 2:])
    if x.shape[-1] > 1:
        out[..., -1] = x[..., -1] > x[..., -2]
    return np.moveaxis(out, -1, axis)


def piptrack(S: np.ndarray, sr: float, n_fft: int = 2048, fmin: float = 150.0,
             fmax: float = 4000.0, threshold: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """librosa.piptrack(S=|stft|, sr, n_fft) as estimate_tuning calls it: the spectral peaks
    (local maxima above a tenth of the frame's peak, between 150 Hz and 4 kHz), refined by
    parabolic interpolation. Returns the peaks' frequencies and magnitudes, (bins, frames)
    arrays that are 0 off the peaks."""
    fmax = min(fmax, sr / 2)
    freqs = np.fft.rfftfreq(n_fft, 1.0 / sr)
    avg = np.gradient(S, axis=0)
    # Vertex offset of the parabola through each bin and its neighbours, 0 where it would
    # fall more than a bin away (or the curvature is 0), and on the edge bins.
    # (librosa's numba kernel promotes to float64 halfway through; so do we)
    a = (S[2:] + S[:-2]).astype(float) - 2.0 * S[1:-1]
    b = (S[2:] - S[:-2]) / 2.0
    shift = np.zeros_like(S)
    with np.errstate(divide="ignore", invalid="ignore"):
        shift[1:-1] = np.where(np.abs(b) >= np.abs(a), 0.0, -b / a)
    dskew = 0.5 * avg * shift
    ref = threshold * S.max(axis=0, keepdims=True)
    band = ((fmin <= freqs) & (freqs < fmax))[:, None]
    idx = np.nonzero(band & localmax(S * (S > ref), axis=0))
    pitches = np.zeros_like(S)
    mags = np.zeros_like(S)
    pitches[idx] = (idx[0] + shift[idx]) * float(sr) / n_fft
    mags[idx] = S[idx] + dskew[idx]
    return pitches, mags


def pitch_tuning(frequencies: np.ndarray, resolution: float = 0.01,
                 bins_per_octave: int = 12) -> float:
    """librosa.pitch_tuning: the most common deviation of `frequencies` from equal
    temperament (A = 440 Hz), as a fraction of a bin in [-0.5, 0.5)."""
    f = np.atleast_1d(frequencies)
    f = f[f > 0]
    if not f.size:
        return 0.0
    residual = np.mod(bins_per_octave * np.log2(f / (440.0 / 16)), 1.0)
    residual[residual >= 0.5] -= 1.0
    bins = np.linspace(-0.5, 0.5, int(np.ceil(1.0 / resolution)) + 1)
    counts, edges = np.histogram(residual, bins)
    return float(edges[np.argmax(counts)])


# --- constant-Q chroma ---------------------------------------------------------------------

def _cqt_filters(sr: float, freqs: np.ndarray, alpha: np.ndarray,
                 scale: float) -> tuple[np.ndarray, int]:
    """One octave's CQT kernels in the frequency domain, as librosa's __vqt_filter_fft with
    norm 1, sparsity 0.01: Hann-windowed complex exponentials of Q = 1/alpha cycles, L1
    normalised, centred in a power-of-two frame; the smallest coefficients carrying 1% of
    each kernel's magnitude are zeroed. Returns (dense complex64 (bins, n_fft/2 + 1), n_fft)."""
    lengths = (1.0 / alpha) * sr / freqs
    n_fft = int(2.0 ** np.ceil(np.log2(lengths.max())))
    basis = np.zeros((len(freqs), n_fft), np.complex64)
    for i, (length, f) in enumerate(zip(lengths, freqs)):
        t = np.arange(-length // 2, length // 2, dtype=float)
        angle = t * 2 * np.pi * f / sr
        sig = (np.cos(angle) + 1j * np.sin(angle)) * hann(len(t))
        sig /= np.sum(np.abs(sig))
        left = (n_fft - len(sig)) // 2
        basis[i, left:left + len(sig)] = sig
    basis *= lengths[:, None] / float(n_fft)
    fb = _fft.fft(basis, n=n_fft, axis=1)[:, :n_fft // 2 + 1]
    # sparsify_rows(quantile=0.01): drop the smallest coefficients up to 1% of the L1 norm
    mags = np.abs(fb)
    ranked = np.sort(mags, axis=1)
    cum = np.cumsum(ranked / mags.sum(axis=1, keepdims=True), axis=1)
    cut = ranked[np.arange(len(fb)), np.argmin(cum < 0.01, axis=1)]
    fb[mags < cut[:, None]] = 0
    fb *= scale
    return fb, n_fft


def cqt_magnitude(y: np.ndarray, sr: float, hop: int = 512, fmin: float = _C1,
                  n_bins: int = 84, bins_per_octave: int = 12) -> np.ndarray:
    """|librosa.cqt(y, sr, hop, fmin, n_bins, bins_per_octave, tuning=0)|: float32
    (n_bins, 1 + len(y) // hop). Octave by octave from the top: each octave's kernels are
    applied to the STFT of the signal at a sample rate halved (soxr HQ, as librosa) per octave."""
    import soxr

    n_octaves = int(np.ceil(n_bins / bins_per_octave))
    ratios = 2.0 ** (np.arange(bins_per_octave, dtype=float) / bins_per_octave)
    freqs = np.sort(np.multiply.outer(2.0 ** np.arange(n_octaves), ratios).ravel()[:n_bins]) * fmin
    logf = np.log2(freqs)  # relative bandwidth from the spacing of neighbouring bins
    bpo = np.empty_like(freqs)
    bpo[0], bpo[-1] = 1 / (logf[1] - logf[0]), 1 / (logf[-1] - logf[-2])
    bpo[1:-1] = 2 / (logf[2:] - logf[:-2])
    alpha = (2.0 ** (2 / bpo) - 1) / (2.0 ** (2 / bpo) + 1)
    # highest frequency the kernels pass; 1.5002 is the Hann window's bandwidth in bins
    # (librosa's WINDOW_BANDWIDTHS["hann"])
    cutoff = np.max(freqs * (1 + 0.5 * 1.50018310546875 * alpha))
    y = np.asarray(y, np.float32)
    # librosa first downsamples as far as the top filter and the hop allow.
    twos = (hop & -hop).bit_length() - 1
    early = min(max(0, int(np.ceil(np.log2(sr / 2.0 / cutoff)) - 1) - 1),
                max(0, twos - n_octaves + 1))
    my_sr, my_hop = float(sr), hop
    if early:
        factor = 2 ** early
        y = _downsample(y, factor, soxr)
        my_sr, my_hop = sr / factor, hop // factor
    ones = None
    out = []
    for i in range(n_octaves):
        sl = slice(n_bins - bins_per_octave * (i + 1), n_bins - bins_per_octave * i)
        sl = slice(max(0, sl.start), sl.stop)
        fb, n_fft = _cqt_filters(my_sr, freqs[sl], alpha[sl], np.sqrt(sr / my_sr))
        if ones is None or len(ones) != n_fft:
            ones = np.ones(n_fft)
        out.append(fb @ stft(y, n_fft, my_hop, window=ones).astype(np.complex64, copy=False))
        if my_hop % 2 == 0:
            my_hop //= 2
            my_sr /= 2.0
            y = _downsample(y, 2, soxr)
    cols = min(o.shape[1] for o in out)
    C = np.concatenate([o[:, :cols] for o in out[::-1]])
    C /= np.sqrt((1.0 / alpha) * sr / freqs)[:, None]  # scale=True: divide by sqrt(length)
    return np.abs(C)


def _downsample(y: np.ndarray, factor: int, soxr) -> np.ndarray:
    """librosa.resample(y, orig_sr=factor, target_sr=1, res_type="soxr_hq", scale=True)."""
    n = int(np.ceil(len(y) / factor))
    z = soxr.resample(y, factor, 1, quality="soxr_hq")
    z = np.pad(z, (0, max(0, n - len(z))))[:n]
    z /= np.sqrt(1.0 / factor)
    return z.astype(np.float32, copy=False)


def chroma_cqt(y: np.ndarray, sr: float, hop: int = 512, tuning: float = 0.0,
               n_chroma: int = 12, n_octaves: int = 7, bins_per_octave: int = 36) -> np.ndarray:
    """librosa.feature.chroma_cqt(y=y, sr=sr, tuning=tuning): float32 (12, frames), the CQT
    from C1 folded onto pitch classes (three bins each, centred on the note), each frame
    scaled to a maximum of 1."""
    fmin = _C1 * 2.0 ** (tuning / bins_per_octave)
    n_bins = n_octaves * bins_per_octave
    C = cqt_magnitude(y, sr, hop, fmin, n_bins, bins_per_octave)
    merge = bins_per_octave // n_chroma
    fold = np.roll(np.repeat(np.eye(n_chroma), merge, axis=1), -(merge // 2), axis=1)
    fold = np.tile(fold, n_octaves)[:, :n_bins].astype(np.float32)
    chroma = fold @ C
    chroma[chroma < 0] = 0.0
    peak = chroma.max(axis=0, keepdims=True).astype(float)
    peak[peak < _TINY32] = 1.0
    return (chroma / peak).astype(np.float32)


# --- onsets, tempo and beats ---------------------------------------------------------------

def onset_strength(S_db: np.ndarray, n_fft: int = 2048, hop: int = 512) -> np.ndarray:
    """librosa.onset.onset_strength(S=S_db, aggregate=np.median): the median over bands of
    the positive dB increase from the previous frame, delayed by lag + n_fft / (2 hop)
    frames so that it lines up with the centred STFT frames."""
    rise = np.maximum(0.0, S_db[:, 1:] - S_db[:, :-1])
    env = np.median(rise, axis=0)
    pad = 1 + n_fft // (2 * hop)
    return np.concatenate([np.zeros(pad, env.dtype), env])[:S_db.shape[1]]


def tempogram(onset: np.ndarray, win_length: int = 384) -> np.ndarray:
    """librosa.feature.tempogram(onset_envelope=onset, win_length): (win_length, frames)
    float64, each frame's Hann-windowed autocorrelation of the onset envelope around it
    (edges padded with linear ramps to 0), scaled to a maximum of 1."""
    n = len(onset)
    half = win_length // 2
    padded = np.pad(onset, (half, half), mode="linear_ramp", end_values=(0, 0))
    frames = np.lib.stride_tricks.sliding_window_view(padded, win_length)[:n]
    n_pad = _fft.next_fast_len(2 * win_length - 1, real=True)
    spec = _fft.rfft(frames * hann(win_length), n=n_pad, axis=-1)
    ac = _fft.irfft(spec.real ** 2 + spec.imag ** 2, n=n_pad, axis=-1)[:, :win_length]
    peak = np.abs(ac).max(axis=1, keepdims=True)
    peak[peak < np.finfo(float).tiny] = 1.0
    return (ac / peak).T


def tempo(tg_mean: np.ndarray, sr: float, hop: int, start_bpm: float = 120.0,
          std_bpm: float = 1.0, max_tempo: float = 320.0) -> float:
    """librosa.feature.tempo(tg=tg_mean[:, None]): the lag of the mean tempogram that is
    best under a log-normal prior around 120 BPM (one octave's deviation), below 320 BPM."""
    n = len(tg_mean)
    bpms = np.full(n, np.inf)
    bpms[1:] = 60.0 * sr / (hop * np.arange(1.0, n))
    prior = -0.5 * ((np.log2(bpms) - np.log2(start_bpm)) / std_bpm) ** 2
    prior[:int(np.argmax(bpms < max_tempo))] = -np.inf
    return float(bpms[np.argmax(np.log1p(1e6 * tg_mean) + prior)])


def beat_track(onset: np.ndarray, bpm: float, frame_rate: float,
               tightness: float = 100.0) -> np.ndarray:
    """librosa.beat.beat_track(onset_envelope=onset, bpm=bpm) (Ellis 2007): frame indices of
    the beats. Dynamic programming over a Gaussian-smoothed onset envelope: each frame's
    best predecessor is half to two beat periods back, penalised by the squared log ratio
    of the gap to the period; backtracked from the last strong peak of the cumulative
    score, and frames at either end below half the beats' RMS local score trimmed."""
    if not onset.any():
        return np.zeros(0, int)
    n = len(onset)
    period = float(np.round(frame_rate * 60.0 / bpm))
    norm = (onset / (onset.std(ddof=1) + _TINY32)).astype(float)
    # librosa's local score sums window[k] * onset[i + K//2 - k] for 1 <= i + K//2 - k:
    # frame 0 of the envelope never enters it.
    norm[0] = 0.0
    window = np.exp(-0.5 * (np.arange(-period, period + 1) * 32.0 / period) ** 2)
    local = np.convolve(norm, window)[int(period):int(period) + n]  # centred ("same")

    # Predecessors lie back[0]..back[-1] frames back, nearest first: librosa keeps the
    # nearest of equal scores. Frames within back[0] of each other cannot be each other's
    # predecessor, so blocks of back[0] frames are solved at once.
    back = np.arange(int(np.round(period / 2)), int(2 * period) + 1)
    back = back[back > 0]
    penalty = tightness * (np.log(back) - np.log(period)) ** 2
    cum = np.empty(n)
    link = np.full(n, -1)
    step = max(1, int(back[0]))
    for b in range(0, n, step):
        i = np.arange(b, min(n, b + step))
        loc = i[:, None] - back[None, :]
        ok = loc >= 0
        score = np.where(ok, cum[np.maximum(loc, 0)] - penalty, -np.inf)
        k = np.argmax(score, axis=1)
        rows = np.arange(len(i))
        found = ok[rows, k]
        cum[i] = np.where(found, local[i] + score[rows, k], local[i])
        link[i] = np.where(found, loc[rows, k], -1)
    # Before the first frame reaching 1% of the best local score, no beat links back.
    strong = np.flatnonzero(local >= 0.01 * local.max())
    link[:strong[0] if strong.size else n] = -1

    peaks = localmax(cum)
    tail = n - 1
    if peaks.any():
        good = np.flatnonzero(peaks & (cum >= 0.5 * np.median(cum[peaks])))
        if good.size:
            tail = int(good[-1])
    beats = np.zeros(n, bool)
    while tail >= 0:
        beats[tail] = True
        tail = link[tail]

    # Trim weak frames at both ends (librosa's __trim_beats).
    smooth = np.convolve(local[beats], np.hanning(5))[2:n + 2]
    threshold = 0.5 * np.sqrt(np.mean(smooth ** 2))
    above = np.flatnonzero(local > threshold)
    if above.size:
        beats[:above[0]] = False
        beats[above[-1] + 1:] = False
    else:
        beats[:] = False
    return np.flatnonzero(beats)
