"""Music drafts: the two measures of keeping the beat beyond chance (BAS gain, beat dip) and
the pipeline keeping, of each take's drafts, the one that keeps the beat best."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_beat_reward import pulsing
from ude_core.errors import UDEError
from ude_core.motion import beats as B

FPS = 20
BEATS = np.arange(5, 160, 10.0) * 3  # 120 BPM, as 60 fps music frames


def test_both_measures_tell_the_beat_from_half_a_beat_late():
    on, late = pulsing(160, BEATS / 3), pulsing(160, BEATS / 3 + 5)
    rng = np.random.default_rng(0)
    assert B.bas_gain(on, FPS, BEATS, rng) > 0.4 > 0.05 > B.bas_gain(late, FPS, BEATS, rng)
    assert B.beat_dip(on, FPS, BEATS) < 0.5 < 0.9 < B.beat_dip(late, FPS, BEATS)  # late: fast on the beat
    assert 0.8 < B.random_beat_dip(on, FPS, BEATS, rng) < 1.1
    assert B.beat_gain(on, FPS, BEATS, rng) > B.beat_gain(late, FPS, BEATS, rng) + 0.8
    assert B.bas_gain(on, FPS, BEATS[:1], rng) is None and B.beat_dip(on, FPS, BEATS[:1]) is None
    assert B.beat_gain(on, FPS, BEATS + 10_000, rng) is None  # every beat after the motion


def test_the_pipeline_keeps_the_draft_that_keeps_the_beat(tmp_path, pulse_song, monkeypatch):
    """Each take is one of its own drafts, the one beat_gain scores highest against the
    segment's own beats; one draft is the plain draw, and the option is checked."""
    from ude_core.conditions.audio import features_from_file, music_beats
    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import UDEPipeline
    from ude_core.models.bundle import init_bundle

    from test_train import tiny_config

    pipe = UDEPipeline.load(init_bundle(tmp_path / "m", tiny_config()))
    song = pulse_song(10.0)  # longer than a window: the sliding steps share keys too
    seg = [Segment("audio", path=str(song))]
    kw = dict(cleanup=False, beat_sync=False, audio_hop=4)
    plain = pipe.generate(seg, Options(samples=2, **kw))
    one = pipe.generate(seg, Options(samples=2, music_drafts=1, **kw))
    assert all(np.array_equal(a.tokens, b.tokens) for a, b in zip(plain, one))
    drafts, draw = [], UDEPipeline._audio_tokens

    def drawn(self, *a, **k):
        drafts.append(draw(self, *a, **k))
        return drafts[-1]

    monkeypatch.setattr(UDEPipeline, "_audio_tokens", drawn)
    seen, real = [], B.beat_gain

    def second(joints, fps, beats, rng, **k):  # the second draft of each take scores highest
        seen.append(np.asarray(beats))
        real(joints, fps, beats, rng, **k)
        return 1.0 if len(seen) % 3 == 2 else 0.0

    monkeypatch.setattr(B, "beat_gain", second)
    picked = pipe.generate(seg, Options(samples=2, music_drafts=3, **kw))
    (rows,) = drafts
    assert len(seen) == 6 and rows.shape[0] == 6 and len({tuple(r) for r in rows.tolist()}) > 1
    assert all(np.array_equal(m.tokens, rows[3 * take + 1].numpy()) for take, m in enumerate(picked))
    # a take's drafts share its noise and condition keys: the reference path, which
    # recomputes every row's condition, draws the same
    pipe.recompute = True
    again = pipe.generate(seg, Options(samples=2, music_drafts=3, **kw))
    pipe.recompute = False
    assert torch.equal(drafts[1], rows) and all(np.array_equal(a.tokens, b.tokens) for a, b in zip(again, picked))
    want = music_beats(features_from_file(str(song)))
    assert len(want) >= 4 and all(np.array_equal(b, want[:len(b)]) for b in seen)
    assert picked[0].provenance["resolved"]["music_drafts"] == 3
    assert plain[0].provenance["resolved"]["music_drafts"] == 1
    with pytest.raises(UDEError, match="music_drafts must be between 1 and 16"):
        pipe.generate(seg, Options(music_drafts=0))


def test_drafts_of_a_prompted_music_segment_share_its_condition(tmp_path, pulse_song):
    """With a prompt (its MATE vector and retrieved clips in the condition), the drafts
    drawn with shared keys are those the reference path draws recomputing every row."""
    from test_utt_additions import bundle_with_additions
    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import UDEPipeline

    pipe = UDEPipeline.load(bundle_with_additions(tmp_path / "m"))
    seg = [Segment("audio", path=str(pulse_song(10.0)), prompt="a happy person dances")]  # two windows
    opts = Options(cleanup=False, beat_sync=False, samples=2, music_drafts=2, audio_hop=10)
    fast = pipe.generate(seg, opts)
    pipe.recompute = True
    slow = pipe.generate(seg, opts)
    assert all(np.array_equal(a.tokens, b.tokens) for a, b in zip(fast, slow))


def test_the_models_music_drafts_serve_only_without_beat_sync(tmp_path, pulse_song, monkeypatch):
    import dataclasses

    from test_train import tiny_config
    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import UDEPipeline
    from ude_core.models.bundle import init_bundle

    pipe = UDEPipeline.load(init_bundle(tmp_path / "m", dataclasses.replace(tiny_config(), music_drafts=3)))
    seg = [Segment("audio", path=str(pulse_song(4.0)))]

    rows, draw = [], UDEPipeline._audio_tokens
    monkeypatch.setattr(UDEPipeline, "_audio_tokens", lambda self, *a, **k: rows.append(a[-1]) or draw(self, *a, **k))

    def drafts(**kw):
        rows.clear()
        said = pipe.generate(seg, Options(cleanup=False, **kw))[0].provenance["resolved"]["music_drafts"]
        assert rows == [said]  # as many rows drawn for the one take as the record says
        return said

    assert drafts() == 1 and drafts(beat_sync=False) == 3  # the sync would put any draft on the beats
    assert drafts(music_drafts=2) == 2 and drafts(beat_sync=False, music_drafts=1) == 1


def test_music_drafts_from_the_command_line_and_the_config():
    import argparse
    import dataclasses

    from ude_core import cli
    from ude_core.models.config import default_config

    p = argparse.ArgumentParser()
    cli.add_generate_arguments(p)
    assert cli.options_from_args(p.parse_args(["--music-drafts", "4"])).music_drafts == 4
    assert cli.options_from_args(p.parse_args([])).music_drafts is None  # the model's
    cfg = default_config()
    assert cfg.music_drafts == 1
    with pytest.raises(UDEError, match="music_drafts must be between 1 and 16"):
        dataclasses.replace(cfg, music_drafts=17).validate()
