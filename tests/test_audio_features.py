"""The run-time audio feature (ude_core.conditions.audio_dsp) against librosa, which defined it.

The model was trained on librosa's numbers; the engine computes them with its own numpy
code so that no numba kernel is compiled on a user's first run. These tests hold the
two equal, column group by column group, on synthetic music and on a chirp with noise,
and check that computing features imports neither numba nor librosa.
"""

import json
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest

sf = pytest.importorskip("soundfile")
librosa = pytest.importorskip("librosa")

from ude_core.conditions import audio as A
from ude_core.conditions import audio_dsp as D
from ude_research.data.music_synth import synthesize

SR = A.SAMPLE_RATE

# Largest allowed |ours - librosa's| per column group, and the smallest correlation.
# (Measured on 30 s of each synthetic genre and a chirp: MFCC and onset bit for bit,
# delta 8e-5 on values of hundreds (1e-6 relative: scipy's Savitzky-Golay rounds a
# little differently), chroma 6e-7, tempogram 3e-8 (its float32 cast); beats equal.)
TOLERANCE = {"mfcc": 1e-3, "mfcc_delta": 1e-3, "chroma": 1e-5, "onset": 1e-5, "tempogram": 1e-5}
GROUPS = {"mfcc": A.MFCC_COLUMNS, "mfcc_delta": A.MFCC_DELTA_COLUMNS, "chroma": A.CHROMA_COLUMNS,
          "onset": slice(A.ONSET_COLUMN, A.ONSET_COLUMN + 1), "tempogram": A.TEMPOGRAM_COLUMNS}


def chirp_and_noise(seconds=5.0, seed=2):
    """A log sweep from 40 Hz to 8 kHz under pink-ish noise and irregular bursts."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SR)) / SR
    f0, f1 = 40.0, 8000.0
    phase = 2 * np.pi * f0 * seconds / np.log(f1 / f0) * ((f1 / f0) ** (t / seconds) - 1)
    y = 0.3 * np.sin(phase) + 0.03 * np.cumsum(rng.standard_normal(len(t))) / np.sqrt(SR)
    y += 0.02 * rng.standard_normal(len(t))
    for c in np.sort(rng.uniform(0.1, seconds - 0.1, 9)):
        i = int(c * SR)
        n = min(2000, len(y) - i)
        y[i:i + n] += 0.5 * np.exp(-np.arange(n) / 300) * rng.standard_normal(n)
    return y.astype(np.float32)


def librosa_features(y):
    """The feature as a sequence of plain librosa calls (Bailando's recipe)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mfcc = librosa.feature.mfcc(S=librosa.power_to_db(librosa.feature.melspectrogram(y=y, sr=SR),
                                                          ref=np.max), n_mfcc=20)
        harmonic, percussive = librosa.effects.hpss(y)
        chroma = librosa.feature.chroma_cqt(y=harmonic, sr=SR, n_chroma=12)
        onset = librosa.onset.onset_strength(y=percussive, aggregate=np.median, sr=SR)
        _, beats = librosa.beat.beat_track(onset_envelope=onset, sr=SR)
        tempogram = librosa.feature.tempogram(onset_envelope=onset, sr=SR, hop_length=512)
    one_hot = np.zeros_like(onset)
    one_hot[beats] = 1.0
    return np.concatenate([mfcc, librosa.feature.delta(mfcc, width=3), chroma, onset[None],
                           one_hot[None], tempogram]).T, beats


@pytest.fixture(scope="module")
def signals():
    return {"synth_swing": synthesize(6.0, genre="swing", seed=5).samples,
            "synth_rock": synthesize(6.0, genre="backbeat_rock", seed=11).samples,
            "chirp_noise": chirp_and_noise(4.0)}


@pytest.fixture(scope="module")
def pairs(signals):
    return {name: (A.audio_features(y), *librosa_features(y)) for name, y in signals.items()}


@pytest.mark.parametrize("name", ["synth_swing", "synth_rock", "chirp_noise"])
def test_every_column_group_equals_librosa(pairs, name):
    ours, ref, _ = pairs[name]
    assert ours.shape == ref.shape and ours.dtype == np.float32
    for group, cols in GROUPS.items():
        a, b = ours[:, cols].astype(float), ref[:, cols].astype(float)
        err = np.abs(a - b).max()
        assert err <= TOLERANCE[group], f"{name} {group}: max |error| {err:.3g}"
        if b.std() > 0:
            assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.999999, f"{name} {group}"
    np.testing.assert_array_equal(ours[:, A.BEAT_COLUMN], ref[:, A.BEAT_COLUMN])


def test_beats_agree_with_librosa_beat_track(pairs, signals):
    for name in ("synth_swing", "synth_rock"):
        ours, _, ref_beats = pairs[name]
        beats = A.music_beats(ours)
        assert len(ref_beats) >= 6
        near = np.abs(ref_beats[:, None] - beats[None]).min(axis=1) <= 1
        assert near.mean() >= 0.95 and abs(len(beats) - len(ref_beats)) <= 1, name
    # the DP on its own, with tempi that give odd and even beat periods
    onset = pairs["synth_rock"][0][:, A.ONSET_COLUMN]
    for bpm in (72.0, 97.0, 123.0, 150.0, 178.0):
        _, ref = librosa.beat.beat_track(onset_envelope=onset, sr=SR, bpm=np.atleast_1d(bpm))
        np.testing.assert_array_equal(D.beat_track(onset, bpm, A.AUDIO_FPS), ref)


def test_building_blocks_equal_librosa(signals):
    y = signals["chirp_noise"]
    spec = D.stft(y)
    np.testing.assert_array_equal(spec, librosa.stft(y, n_fft=2048))
    np.testing.assert_array_equal(D.mel_filters(SR), librosa.filters.mel(sr=SR, n_fft=2048))
    np.testing.assert_array_equal(D.istft(spec, len(y)), librosa.istft(spec, n_fft=2048, length=len(y)))
    mfcc = librosa.feature.mfcc(y=y, sr=SR, n_mfcc=20)
    for width in (3, 9):
        np.testing.assert_allclose(D.delta(mfcc, width), librosa.feature.delta(mfcc, width=width),
                                   rtol=1e-5, atol=1e-4)
    mag = np.abs(spec)
    for got, want in zip(D.piptrack(mag, SR), librosa.piptrack(S=mag, sr=SR, n_fft=2048)):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    freqs = np.geomspace(100, 2000, 500) * (1 + 0.001 * np.sin(np.arange(500)))
    assert D.pitch_tuning(freqs, 0.01, 36) == librosa.pitch_tuning(freqs, resolution=0.01, bins_per_octave=36)
    for tuning in (0.0, -0.21, 0.37):
        np.testing.assert_allclose(D.chroma_cqt(y, SR, tuning=tuning),
                                   librosa.feature.chroma_cqt(y=y, sr=SR, tuning=tuning), atol=1e-5)
    onset = librosa.onset.onset_strength(y=y, sr=SR)
    tg = D.tempogram(onset, 480).mean(axis=1).astype(np.float32)
    assert D.tempo(tg, SR, 512) == librosa.feature.tempo(tg=tg[:, None], sr=SR, hop_length=512)[0]


def test_hpss_is_librosa_s_bit_for_bit(signals):
    y = signals["synth_rock"][:3 * SR]
    for got, want in zip(D.hpss(y), librosa.effects.hpss(y)):
        assert got.dtype == want.dtype and np.array_equal(got, want)


_CHILD = textwrap.dedent("""
    import json, sys, time
    t = time.perf_counter()
    from ude_core.conditions import audio as A
    times = {}
    for path in sys.argv[1:]:
        t0 = time.perf_counter()
        y = A.load_audio(path)
        times[path.rsplit(".", 1)[1]] = round(time.perf_counter() - t0, 3)
    f = A.features_from_file(sys.argv[1])
    print(json.dumps({"loaded": sorted(m for m in ("numba", "librosa", "audioread", "llvmlite")
                                       if m in sys.modules),
                      "beats": int(A.music_beats(f).size), "shape": list(f.shape),
                      "decode": times, "total": round(time.perf_counter() - t, 3)}))
""")


def test_features_and_decoding_import_neither_numba_nor_librosa(tmp_path):
    y = synthesize(4.0, genre="four_on_the_floor", seed=1, bpm=120.0).samples
    paths = [tmp_path / "song.wav"]
    sf.write(str(paths[0]), y, SR)
    from scipy.signal import resample_poly

    y22 = resample_poly(y, 735, 1024).astype(np.float32)  # 22050 Hz (mp3 allows few rates)
    stereo = np.stack([y22, 0.5 * y22], 1)
    for ext in ("flac", "ogg", "mp3"):
        if ext.upper() in sf.available_formats():
            paths.append(tmp_path / f"song.{ext}")
            sf.write(str(paths[-1]), stereo, 22050)
    out = subprocess.run([sys.executable, "-c", _CHILD, *map(str, paths)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["loaded"] == []
    assert got["shape"] == [1 + len(y) // 512, 438] and got["beats"] >= 4
    assert set(got["decode"]) == {p.suffix[1:] for p in paths}
    assert max(got["decode"].values()) < 5.0  # no slow first call (typically 0.01-0.3 s)


def test_thirty_seconds_of_music_take_seconds():
    y = synthesize(30.0, genre="backbeat_rock", seed=3, bpm=123.0).samples
    t = time.perf_counter()
    f = A.audio_features(y)
    took = time.perf_counter() - t
    assert f.shape == (1801, 438) and np.isfinite(f).all()
    assert len(A.music_beats(f)) >= 50  # 123 BPM for 30 s
    assert took < 15.0, f"{took:.1f} s for 30 s of music (typically 1.5-3 s on two cores)"
