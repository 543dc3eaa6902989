"""Beat joins: where text meets music, the join lands on the nearest beat of the music."""

import numpy as np
import pytest
import soundfile as sf

from ude_core.conditions.audio import BEAT_COLUMN, features_from_file, music_beats
from ude_core.inference.chain import _nearest_beat, plan_chain
from ude_core.inference.job import Options, Segment, parse_job_text
from ude_core.inference.pipeline import UDEPipeline
from ude_core.models.bundle import init_bundle
from ude_core.models.config import default_config

CONFIG = default_config()
PHASE, PERIOD, LENGTH = 0.1, 0.5, 10.0  # the fake song's beats: 0.1 s, 0.6 s, ... (120 BPM)


def fake_features(seg, refuse_silence=True):
    """Features of a 10 s song whose beat column marks 0.1 + 0.5 k seconds."""
    start = seg.start or 0.0
    end = LENGTH if seg.end is None else min(seg.end, LENGTH)
    n = 1 + int(round((end - start) * 60))
    raw = np.zeros((n, CONFIG.audio_dim), np.float32)
    t = start + np.arange(n) / 60
    raw[np.abs((t - PHASE + PERIOD / 2) % PERIOD - PERIOD / 2) < 0.5 / 60, BEAT_COLUMN] = 1
    return raw


def plan(segments, **options):
    return plan_chain(segments, Options(**options).validate(), CONFIG, fake_features, lambda path: LENGTH)


def text(seconds=3.0):
    return Segment("text", prompt="a person waves", seconds=seconds)


def music(start=0.6, end=4.5):
    return Segment("audio", path="song.wav", start=start, end=end)


def test_nearest_beat_within_half_a_beat():
    beats = np.array([0.1, 0.6, 1.1, 1.6])
    assert _nearest_beat(beats, 0.0, 20, low=-1, high=9) == 2
    assert _nearest_beat(beats, 0.45, 20, low=-1, high=9) == 3
    assert _nearest_beat(beats, 1.0, 20, low=1.2, high=9) == 0  # 1.1 is out of range, 1.6 too far
    assert _nearest_beat(beats, 3.0, 20, low=-1, high=9) == 0  # no beat within half a beat
    assert _nearest_beat(np.array([0.3]), 0.3, 20, low=-1, high=9) == 0  # one beat: no interval


@pytest.mark.parametrize("start, shift", [(0.6, 0), (0.7, -2), (0.45, 3), (0.35, -5)])
def test_text_then_music_starts_the_music_on_a_beat(start, shift):
    a, m = plan([text(), music(start=start)], beat_sync=False)
    assert a.frames == 60 + shift and a.tokens == round(a.frames / 4)
    assert m.start == pytest.approx(start + shift / 20)
    assert abs((m.start - PHASE) / PERIOD - round((m.start - PHASE) / PERIOD)) < 0.05
    # the music keeps its place on the timeline: where its asked range would have ended
    (plain_text, plain_music) = plan([text(), music(start=start)], beat_sync=False, beat_joins=False)
    assert a.frames + m.frames == plain_text.frames + plain_music.frames


def test_music_then_text_ends_the_music_on_a_beat():
    m, a = plan([music(0.6, 4.5), text(2.0)], beat_sync=False)
    plain_m, plain_a = plan([music(0.6, 4.5), text(2.0)], beat_sync=False, beat_joins=False)
    assert plain_m.frames == 76 and plain_m.end == pytest.approx(4.4)  # whole tokens of 3.9 s
    assert m.frames == 80 and m.end == pytest.approx(4.6) and a.frames == 36  # the beat at 4.6
    assert m.tokens == 20 and m.raw.shape[0] == 240
    assert m.frames + a.frames == plain_m.frames + plain_a.frames


def test_text_music_text_and_the_timeline():
    plans = plan([text(), music(0.7, 4.5), text(2.0)])
    plain = plan([text(), music(0.7, 4.5), text(2.0)], beat_joins=False)
    assert [p.frames for p in plans] != [p.frames for p in plain]
    assert sum(p.frames for p in plans) == sum(p.frames for p in plain)
    assert plans[1].sync is not None and plans[1].sync.music_bpm == pytest.approx(120, rel=0.05)


def test_joins_that_stay_where_they_are():
    # a text of one token is not shortened further
    (a, _) = plan([Segment("text", prompt="x", seconds=0.2), music(start=0.7)], beat_sync=False)
    assert a.frames == 4
    # music at the very start of the file: the beats near 0 are 0.1 s later, so it moves there...
    (_, m) = plan([text(), music(start=0.0)], beat_sync=False)
    assert m.start == pytest.approx(0.1)
    # ...but music that runs to the file's end cannot end after it
    m, _ = plan([music(8.0, None), text()], beat_sync=False)
    assert m.end <= LENGTH
    # text next to text, music next to music: nothing moves
    assert [p.frames for p in plan([text(), text(2.0)])] == [60, 40]
    assert [p.shift_end for p in plan([music(0.7, 3.0), music(3.0, 5.0)], beat_sync=False)] == [0, 0]


def test_beat_joins_in_job_files(tmp_path):
    (job,) = parse_job_text('beat_joins = false\n[[segments]]\nkind = "text"\nprompt = "x"\nseconds = 1\n',
                            tmp_path)
    assert job.options.beat_joins is False


@pytest.fixture(scope="module")
def song(tmp_path_factory):
    """Clicks at 0.1 + 0.5 k s (120 BPM) over a quiet tone: one clear beat per click."""
    sr = 22050
    y = 0.05 * np.sin(2 * np.pi * 220 * np.arange(int(sr * 10.5)) / sr)
    n = int(0.05 * sr)
    click = 0.5 * np.random.default_rng(0).normal(size=n) * np.exp(-np.arange(n) / (0.01 * sr))
    for k in range(21):
        i = int((0.1 + 0.5 * k) * sr)
        y[i:i + n] += click[:len(y[i:i + n])]
    path = tmp_path_factory.mktemp("audio") / "clicks.wav"
    sf.write(path, y, sr)
    return path


def test_a_generated_chain_joins_on_the_songs_beats(tmp_path, song):
    path = tmp_path / "ude"
    init_bundle(path, default_config(), seed=0)
    pipe = UDEPipeline.load(path)
    segments = [text(), Segment("audio", path=str(song), start=2.7, end=7.4), text(2.0)]
    (m,) = pipe.generate(segments, Options(seed=2))
    beats = music_beats(features_from_file(song)) / 60  # the beats of the whole song
    used = m.provenance["segments"][1]
    for t in (used["start"], used["end"]):
        assert np.abs(beats - t).min() <= 0.5 / 20 + 1 / 60  # on a beat, to the frame
    assert abs(used["start"] - 2.7) <= 0.25 + 0.025 and used["frames"][0] != 60
    assert m.segments.tolist() == [[s["frames"][0], s["frames"][1], k] for s, k in
                                   zip(m.provenance["segments"], (0, 1, 0))]
    (plain,) = pipe.generate(segments, Options(seed=2, beat_joins=False))
    assert plain.num_frames == m.num_frames and plain.segments[0].tolist() == [0, 60, 0]
