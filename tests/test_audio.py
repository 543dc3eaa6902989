"""The 438-number audio feature and the audio loader."""

import numpy as np
import pytest

sf = pytest.importorskip("soundfile")
librosa = pytest.importorskip("librosa")

from ude_core.conditions import audio as A
from ude_core.errors import UDEError

SR = A.SAMPLE_RATE


def click_track(seconds=8.0, bpm=120.0, sr=SR, first=0.25):
    """Short noise bursts on every beat, over a quiet chord; clicks at `first + k * 60/bpm`."""
    rng = np.random.default_rng(0)
    t = np.arange(int(seconds * sr)) / sr
    y = 0.05 * (np.sin(2 * np.pi * 220 * t) + np.sin(2 * np.pi * 330 * t))
    times = np.arange(first, seconds - 0.05, 60.0 / bpm)
    for c in times:
        i = int(c * sr)
        n = min(len(y) - i, int(0.03 * sr))
        y[i:i + n] += 0.8 * np.exp(-np.arange(n) / (0.005 * sr)) * rng.standard_normal(n)
    return y.astype(np.float32), times


def music(seconds, sr=SR, seed=1):
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * sr)) / sr
    y = 0.02 * rng.standard_normal(len(t))
    for f in (196.0, 246.9, 293.7):
        y += 0.1 * np.sin(2 * np.pi * f * t * (1 + 0.002 * np.sin(0.7 * t)))
    for c in np.arange(0.1, seconds, 0.45):
        i = int(c * sr)
        n = min(len(t) - i, 1500)
        y[i:i + n] += 0.7 * np.exp(-np.arange(n) / 250) * rng.standard_normal(n)
    return y.astype(np.float32)


def write(path, y, sr, **kw):
    sf.write(str(path), y, sr, **kw)
    return path


def plain_recipe(y):
    """Bailando's recipe as a sequence of plain librosa calls on the whole signal."""
    mel_db = librosa.power_to_db(librosa.feature.melspectrogram(y=y, sr=SR), ref=np.max)
    mfcc = librosa.feature.mfcc(S=mel_db, n_mfcc=20)
    delta = librosa.feature.delta(mfcc, width=3)
    harmonic, percussive = librosa.effects.hpss(y)
    chroma = librosa.feature.chroma_cqt(y=harmonic, sr=SR, n_chroma=12)
    onset = librosa.onset.onset_strength(y=percussive, aggregate=np.median, sr=SR)
    _, beats = librosa.beat.beat_track(onset_envelope=onset, sr=SR)
    one_hot = np.zeros_like(onset)
    one_hot[beats] = 1.0
    tempogram = librosa.feature.tempogram(onset_envelope=onset, sr=SR, hop_length=512)
    return np.concatenate([mfcc, delta, chroma, onset[None], one_hot[None], tempogram]).T


# --- layout and content ----------------------------------------------------------------------

def test_constants_and_column_layout():
    assert (A.AUDIO_DIM, A.BEAT_COLUMN, A.AUDIO_FPS, A.SAMPLE_RATE) == (438, 53, 60, 30720)
    assert A.SAMPLE_RATE / A.HOP_LENGTH == A.AUDIO_FPS
    widths = [A.MFCC_COLUMNS, A.MFCC_DELTA_COLUMNS, A.CHROMA_COLUMNS,
              slice(A.ONSET_COLUMN, A.ONSET_COLUMN + 1), slice(A.BEAT_COLUMN, A.BEAT_COLUMN + 1),
              A.TEMPOGRAM_COLUMNS]
    assert [s.stop - s.start for s in widths] == [20, 20, 12, 1, 1, 384]
    assert all(a.stop == b.start for a, b in zip(widths, widths[1:]))
    assert widths[-1].stop == 438 and A.AUDIO_FRAMES_PER_TOKEN == 12


def test_click_track_beats_and_onsets_land_on_the_clicks():
    y, clicks = click_track(8.0, bpm=120.0)
    f = A.audio_features(y)
    assert f.shape == (1 + len(y) // 512, 438) and f.dtype == np.float32
    assert abs(len(f) - 8.0 * 60) <= 1
    assert np.isfinite(f).all()
    click_frames = np.rint(clicks * 60).astype(int)
    beats = A.music_beats(f)
    assert len(beats) >= len(clicks) - 3
    # every detected beat sits on a click (onset envelope lags by a frame at most)
    assert np.abs(beats[:, None] - click_frames[None]).min(axis=1).max() <= 2
    assert np.median(np.diff(beats)) == pytest.approx(30, abs=1)  # 120 BPM at 60 fps
    onset = f[:, A.ONSET_COLUMN]
    peaks = [int(np.argmax(onset[c - 5:c + 6])) + c - 5 for c in click_frames[1:-1]]
    assert np.abs(np.array(peaks) - click_frames[1:-1]).max() <= 2
    between = onset[np.rint((clicks[1:-1] + 0.25) * 60).astype(int)]
    assert onset[peaks].min() > 5 * between.max()
    # the tempogram is normalised per frame and the chroma is within [0, 1]
    assert np.allclose(f[:, A.TEMPOGRAM_COLUMNS].max(axis=1), 1.0, atol=1e-5)
    assert f[:, A.CHROMA_COLUMNS].min() >= 0 and f[:, A.CHROMA_COLUMNS].max() <= 1 + 1e-6


def test_matches_the_plain_librosa_recipe_column_for_column():
    y = music(6.0)
    ref = plain_recipe(y)
    f = A.audio_features(y)
    assert f.shape == ref.shape
    np.testing.assert_allclose(f, ref, rtol=1e-4, atol=1e-4)


def test_chunked_matches_unchunked():
    y = music(20.0)
    whole = A.audio_features(y, chunk_seconds=1e9)
    chunked = A.audio_features(y, chunk_seconds=5.0, margin_seconds=2.0)
    np.testing.assert_allclose(chunked, whole, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(A.music_beats(chunked), A.music_beats(whole))
    # without margins the chunk edges show: the comparison above can fail
    bare = A.audio_features(y, chunk_seconds=5.0, margin_seconds=0.0)
    assert np.abs(bare - whole).max() > 1e-2


def test_silence_gives_finite_features():
    y = np.zeros(SR, np.float32)
    assert A.is_silent(y)
    f = A.audio_features(y)
    assert f.shape == (61, 438) and np.isfinite(f).all()
    assert len(A.music_beats(f)) == 0
    assert not A.is_silent(music(1.0))


def test_clipped_and_hot_audio_is_fine():
    t = np.arange(2 * SR) / SR
    y = np.clip(3.0 * np.sin(2 * np.pi * 110 * t), -1.0, 1.0).astype(np.float32)
    assert np.isfinite(A.audio_features(y)).all()
    assert np.isfinite(A.audio_features(1.5 * y)).all()  # float data past full scale


def test_feature_input_checks():
    with pytest.raises(UDEError, match="NaN"):
        A.audio_features(np.array([0.0, np.nan] * 5000, np.float32))
    with pytest.raises(UDEError, match="mono"):
        A.audio_features(np.zeros((2, 10000), np.float32))
    with pytest.raises(UDEError, match="shorter than one motion token"):
        A.audio_features(np.zeros(1000, np.float32))
    assert A.audio_features(np.zeros(int(0.2 * SR), np.float32)).shape == (13, 438)


def test_frame_rate_conversions():
    np.testing.assert_array_equal(A.audio_to_motion_frames([0, 3, 6, 59, 61]), [0, 1, 2, 20, 20])
    np.testing.assert_array_equal(A.motion_to_audio_frames([0, 1, 2, 40]), [0, 3, 6, 120])
    assert A.audio_to_motion_frames(A.motion_to_audio_frames(np.arange(50))).tolist() == list(range(50))
    assert A.audio_to_motion_frames([60], motion_fps=30).tolist() == [30]
    f = np.zeros((100, 438), np.float32)
    f[[5, 35, 65], A.BEAT_COLUMN] = 1
    assert A.music_beats(f).tolist() == [5, 35, 65]


# --- loading -----------------------------------------------------------------------------------

@pytest.mark.parametrize("rate", [8000, 44100, 96000])
def test_any_sample_rate_is_resampled_to_30720(tmp_path, rate):
    t = np.arange(int(1.5 * rate)) / rate
    path = write(tmp_path / f"tone{rate}.wav", 0.5 * np.sin(2 * np.pi * 440 * t), rate)
    y = A.load_audio(path)
    assert y.dtype == np.float32 and y.ndim == 1
    assert abs(len(y) - 1.5 * SR) <= 2
    spectrum = np.abs(np.fft.rfft(y[SR // 4:SR // 4 + SR]))  # 1 s: 1 Hz bins
    assert abs(int(np.argmax(spectrum)) - 440) <= 1
    assert 0.45 < np.abs(y[1000:-1000]).max() < 0.55


def test_stereo_is_averaged_to_mono(tmp_path):
    y = music(1.0, sr=44100)
    mono = A.load_audio(write(tmp_path / "mono.wav", y, 44100, subtype="FLOAT"))
    same = A.load_audio(write(tmp_path / "same.wav", np.stack([y, y], 1), 44100, subtype="FLOAT"))
    np.testing.assert_allclose(same, mono, atol=1e-6)
    lr = A.load_audio(write(tmp_path / "lr.wav", np.stack([y, 0 * y], 1), 44100, subtype="FLOAT"))
    np.testing.assert_allclose(lr, 0.5 * mono, atol=1e-6)
    opposite = A.load_audio(write(tmp_path / "opp.wav", np.stack([y, -y], 1), 44100))
    assert A.is_silent(opposite)


def test_loader_matches_librosa_load(tmp_path):
    path = write(tmp_path / "m.wav", np.stack([music(2.0, 48000), music(2.0, 48000, 2)], 1), 48000)
    y = A.load_audio(path)
    ref, _ = librosa.load(str(path), sr=SR, mono=True)
    assert abs(len(y) - len(ref)) <= 1
    n = min(len(y), len(ref))
    np.testing.assert_allclose(y[:n], ref[:n], atol=1e-5)


def test_start_end_range(tmp_path):
    y = music(5.0, sr=44100)
    path = write(tmp_path / "m.flac", y, 44100)
    full = A.load_audio(path)
    part = A.load_audio(path, start=1.0, end=3.0)
    assert abs(len(part) - 2 * SR) <= 2
    # away from the resampler's edges the excerpt is the same audio
    np.testing.assert_allclose(part[2000:-2000], full[SR + 2000:3 * SR - 2000], atol=2e-3)
    tail = A.load_audio(path, start=4.0)
    assert abs(len(tail) - SR) <= 2
    head = A.load_audio(path, end=0.5)
    assert abs(len(head) - SR // 2) <= 2
    # a few ms past the end (strip lengths rounded up) means "to the end"
    assert len(A.load_audio(path, start=4.0, end=5.01)) == len(tail)
    f = A.features_from_file(path, 1.0, 3.0)
    assert abs(len(f) - 120) <= 1


def test_only_the_requested_range_is_read(tmp_path, monkeypatch):
    rate = 8000
    path = write(tmp_path / "long.wav", music(60.0, sr=rate), rate, subtype="PCM_16")
    read = []
    original = sf.SoundFile.read

    def counting_read(self, frames=-1, *args, **kw):
        out = original(self, frames, *args, **kw)
        read.append(len(out))
        return out

    monkeypatch.setattr(sf.SoundFile, "read", counting_read)
    y = A.load_audio(path, start=50.0, end=52.0)
    assert abs(len(y) - 2 * SR) <= 2
    assert sum(read) == 2 * rate


@pytest.mark.parametrize("ext", ["wav", "ogg", "flac", "mp3"])
def test_file_formats(tmp_path, ext):
    if ext.upper() not in sf.available_formats():
        pytest.skip(f"this libsndfile cannot write {ext}")
    y, _ = click_track(3.0, sr=44100)
    path = write(tmp_path / f"c.{ext}", np.stack([y, y], 1), 44100)
    f = A.features_from_file(path)
    assert abs(len(f) - 180) <= 4  # lossy codecs pad a little
    assert f.shape[1] == 438 and np.isfinite(f).all()
    assert len(A.music_beats(f)) >= 3


# --- errors ---------------------------------------------------------------------------------------

@pytest.fixture
def two_second_file(tmp_path):
    return write(tmp_path / "two.wav", music(2.0, sr=22050), 22050)


def test_missing_corrupt_and_empty_files(tmp_path):
    with pytest.raises(UDEError, match="not found.*nope.wav"):
        A.load_audio(tmp_path / "nope.wav")
    with pytest.raises(UDEError, match="folder"):
        A.load_audio(tmp_path)
    empty = tmp_path / "empty.wav"
    empty.write_bytes(b"")
    with pytest.raises(UDEError, match="empty.wav is empty"):
        A.load_audio(empty)
    junk = tmp_path / "junk.wav"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(UDEError, match="cannot read audio file .*junk.wav"):
        A.load_audio(junk)
    no_frames = write(tmp_path / "none.wav", np.zeros(0, np.float32), 22050)
    with pytest.raises(UDEError, match="none.wav contains no samples"):
        A.load_audio(no_frames)


def test_truncated_file_reads_what_is_there(tmp_path):
    path = write(tmp_path / "cut.wav", music(2.0, sr=22050), 22050, subtype="PCM_16")
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    y = A.load_audio(path)
    assert abs(len(y) - SR) < 0.05 * SR


def test_range_errors_name_the_file_and_its_duration(two_second_file):
    p = two_second_file
    with pytest.raises(UDEError, match=r"two.wav.*start 3 s.*duration 2.00 s"):
        A.load_audio(p, start=3.0)
    with pytest.raises(UDEError, match=r"two.wav.*end 2.5 s.*duration 2.00 s"):
        A.load_audio(p, end=2.5)
    with pytest.raises(UDEError, match="must be after start"):
        A.load_audio(p, start=1.0, end=0.5)
    with pytest.raises(UDEError, match="must be after start"):
        A.load_audio(p, start=1.0, end=1.0)
    with pytest.raises(UDEError, match="negative"):
        A.load_audio(p, start=-1.0)
    with pytest.raises(UDEError, match="shorter than one motion token"):
        A.load_audio(p, start=1.0, end=1.1)
    assert abs(len(A.load_audio(p, start=1.0, end=1.2)) - 0.2 * SR) <= 2


def test_too_short_file_and_nan_samples(tmp_path):
    short = write(tmp_path / "short.wav", music(0.1, sr=22050), 22050)
    with pytest.raises(UDEError, match=r"short.wav is 0.100 s long, shorter than one motion token"):
        A.load_audio(short)
    y = music(1.0, sr=22050)
    y[5000] = np.nan
    bad = write(tmp_path / "nan.wav", y, 22050, subtype="FLOAT")
    with pytest.raises(UDEError, match="nan.wav contains NaN"):
        A.load_audio(bad)
