"""UDEPipeline end to end on a randomly initialised default model."""

import numpy as np
import pytest

from ude_core.models.bundle import init_bundle, load_bundle
from ude_core.models.config import default_config
from ude_core.errors import Cancelled, UDEError
from ude_core.inference.job import Options, Segment
from ude_core.motion.motion import KIND_AUDIO, KIND_TEXT
from ude_core.inference.pipeline import PREFIX_TOKENS, UDEPipeline


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "ude"
    init_bundle(path, default_config(), seed=0)
    return path


@pytest.fixture(scope="module")
def pipe(model_dir):
    return UDEPipeline.load(model_dir)


@pytest.fixture(scope="module")
def song(pulse_song):
    return pulse_song(10.5, stereo=True)


def spy_prefixes(pipe, monkeypatch) -> list:
    """The prefix each call of the UTT's sampler gets (None: none), in the order of the calls."""
    seen = []
    original = pipe.bundle.utt.sample

    def spy(*args, prefix=None, **kw):
        seen.append(None if prefix is None else prefix.clone())
        return original(*args, prefix=prefix, **kw)

    monkeypatch.setattr(pipe.bundle.utt, "sample", spy)
    return seen


def text(prompt="a person waves with the left hand", seconds=2.0):
    return Segment("text", prompt=prompt, seconds=seconds)


def test_text_gives_motion_of_the_asked_length(pipe):
    (m,) = pipe.generate([text(seconds=2.0)])
    assert m.fps == 20 and m.num_frames == 40 and len(m.tokens) == 10
    assert m.segments.tolist() == [[0, 40, KIND_TEXT]]
    assert m.texts == ["a person waves with the left hand"]
    assert np.isfinite(m.poses).all() and np.isfinite(m.trans).all()


def test_seed_is_deterministic_and_samples_differ(pipe):
    a = pipe.generate([text()], Options(seed=7, samples=3))
    b = pipe.generate([text()], Options(seed=7, samples=3))
    c = pipe.generate([text()], Options(seed=8, samples=1))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.tokens, y.tokens)
        np.testing.assert_array_equal(x.poses, y.poses)
    assert len({tuple(m.tokens) for m in a}) == 3
    assert tuple(c[0].tokens) != tuple(a[0].tokens)


def test_top_k_defaults_to_the_models_and_0_means_all_tokens(model_dir, monkeypatch):
    pipe = UDEPipeline.load(model_dir)
    monkeypatch.setattr(pipe.config, "top_k", 7)
    seen = []
    original = pipe.bundle.utt.sample
    monkeypatch.setattr(pipe.bundle.utt, "sample", lambda *a, **k: seen.append(k["top_k"]) or original(*a, **k))
    for options in (Options(), Options(top_k=3), Options(top_k=0)):
        pipe.generate([text()], options)
    assert seen == [7, 3, None]
    with pytest.raises(UDEError, match="top_k must be 0"):
        Options(top_k=-1).validate()


def test_chained_segments_carry_the_8_token_prefix(pipe, song, monkeypatch):
    seen = spy_prefixes(pipe, monkeypatch)
    (m,) = pipe.generate([text(seconds=3.0), Segment("audio", path=str(song), start=0.5, end=4.5),
                          text("someone walks backwards", seconds=2.0)],
                         Options(seed=1, beat_sync=False, beat_joins=False))
    assert m.segments.tolist() == [[0, 60, KIND_TEXT], [60, 140, KIND_AUDIO], [140, 180, KIND_TEXT]]
    assert seen[0].shape[1] == 0
    first, second = m.tokens[:15], m.tokens[15:35]
    np.testing.assert_array_equal(seen[1][0].numpy(), first[-PREFIX_TOKENS:])
    np.testing.assert_array_equal(seen[2][0].numpy(), second[-PREFIX_TOKENS:])


def test_audio_length_follows_the_range(pipe, song):
    (m,) = pipe.generate([Segment("audio", path=str(song), start=1.0, end=3.0)])
    assert m.num_frames == 40 and m.segments.tolist() == [[0, 40, KIND_AUDIO]]


def test_long_audio_slides_the_window(pipe, song, monkeypatch):
    calls = []
    original = pipe.bundle.utt.sample_after  # one sliding step of the fast path
    monkeypatch.setattr(pipe.bundle.utt, "sample_after",
                        lambda *a, **k: calls.append(k["prefix"].shape[1]) or original(*a, **k))
    (m,) = pipe.generate([Segment("audio", path=str(song))], Options(beat_sync=False))  # one token per slot
    tokens = int(10.5 * 60) // 12
    assert len(m.tokens) == tokens and m.num_frames == 4 * tokens
    # the first window predicts 40 tokens at once, then one step per token with 39 of context
    assert len(calls) == tokens - 40 and set(calls) == {39}


def test_audio_hop_slides_several_tokens_per_window(pipe, song, monkeypatch):
    (one,) = pipe.generate([Segment("audio", path=str(song))], Options(seed=4, audio_hop=1, beat_sync=False))
    windows = []
    original = pipe.bundle.mate.forward
    monkeypatch.setattr(pipe.bundle.mate, "forward", lambda *a, **k: windows.append(a[0].shape) or original(*a, **k))
    (hop,) = pipe.generate([Segment("audio", path=str(song))], Options(seed=4, audio_hop=8, beat_sync=False))
    tokens = int(10.5 * 60) // 12
    assert len(hop.tokens) == tokens and hop.num_frames == 4 * tokens
    # MATE encodes the first window, then batches of windows: one per 8 tokens
    assert sum(w[0] for w in windows) == 1 + -(-(tokens - 40) // 8) and {w[1] for w in windows} == {480}
    np.testing.assert_array_equal(hop.tokens[:40], one.tokens[:40])  # the first window is the same
    pipe.recompute = True
    try:
        (again,) = pipe.generate([Segment("audio", path=str(song))], Options(seed=4, audio_hop=8, beat_sync=False))
    finally:
        pipe.recompute = False
    np.testing.assert_array_equal(again.tokens, hop.tokens)
    with pytest.raises(UDEError, match="audio_hop"):
        Options(audio_hop=0).validate()


def test_text_longer_than_the_block_slides(pipe):
    (m,) = pipe.generate([text(seconds=40.0)], Options(seed=2))
    assert len(m.tokens) == 200 and m.num_frames == 800


def test_diffusion_decoder_is_seeded_and_diverse(pipe):
    a = pipe.generate([text()], Options(seed=3, samples=2, decoder="dmd", steps=5))
    b = pipe.generate([text()], Options(seed=3, samples=2, decoder="dmd", steps=5))
    np.testing.assert_array_equal(a[0].poses, b[0].poses)
    assert a[0].num_frames == 40
    assert not np.allclose(a[0].poses, a[1].poses)


def _path(m):
    """Pelvis height and floor speed per frame: what the root channels carry."""
    return m.trans[:, 1], np.linalg.norm(np.diff(m.trans[:, [0, 2]], axis=0), axis=1)


def test_diffusion_decoder_keeps_the_codebooks_root(pipe, model_dir):
    opts = dict(seed=5, cleanup=False)
    (vq,) = pipe.generate([text()], Options(**opts))
    (dmd,) = pipe.generate([text()], Options(decoder="dmd", steps=5, **opts))
    np.testing.assert_array_equal(dmd.tokens, vq.tokens)
    for a, b in zip(_path(dmd), _path(vq)):
        np.testing.assert_allclose(a, b, atol=1e-4)
    assert not np.allclose(dmd.poses, vq.poses, atol=1e-3)  # the body is the DMD's own
    bundle = load_bundle(model_dir)
    bundle.config.dmd.vq_root = False
    (free,) = UDEPipeline(bundle).generate([text()], Options(decoder="dmd", steps=5, **opts))
    assert not np.allclose(_path(free)[1], _path(vq)[1], atol=1e-3)


def test_progress_and_cancel(pipe):
    stages = []
    pipe.generate([text()], progress=lambda stage, f: stages.append((stage, f)))
    assert any("sampling" in s for s, _ in stages) and stages[-1] == ("decoding", 1.0)
    assert all(0.0 <= f <= 1.0 for _, f in stages)
    with pytest.raises(Cancelled):
        pipe.generate([text()], cancel=lambda: True)


@pytest.mark.parametrize("segments, message", [
    ([], "no segments"),
    ([Segment("text", prompt="  ", seconds=2)], "empty prompt"),
    ([Segment("text", prompt="x", seconds=-1)], "positive"),
    ([Segment("audio", path="/nonexistent/a.wav")], "a.wav"),
])
def test_bad_segments_are_one_line_errors(pipe, segments, message):
    with pytest.raises(UDEError, match=message) as e:
        pipe.generate(segments)
    assert "\n" not in str(e.value)


def test_audio_range_outside_the_file(pipe, song):
    with pytest.raises(UDEError, match="song.wav"):
        pipe.generate([Segment("audio", path=str(song), start=20, end=30)])


def test_text_encoder_mismatch_is_a_clear_error(model_dir):
    bundle = load_bundle(model_dir)
    bundle.config.text_encoder = "clip-vit-b32"
    pipe = UDEPipeline(bundle)
    with pytest.raises(UDEError, match="clip"):
        pipe.generate([text()])


def test_a_config_at_odds_with_the_front_ends_is_a_clear_error(song):
    """config.json's text_dim and audio_dim must be what the text encoder and the music
    features give: the user's bundle is at fault, not our code (MATE's own shape check)."""
    from ude_core.models.bundle import Bundle, build_modules

    cfg = default_config()
    cfg.text_dim, cfg.audio_dim = 100, 400
    pipe = UDEPipeline(Bundle(None, cfg, build_modules(cfg), {}))
    with pytest.raises(UDEError, match="text_dim 100 but its text encoder minilm-l6-v2 gives 384"):
        pipe.generate([text()])
    with pytest.raises(UDEError, match="audio_dim 400 but the music features have 438"):
        pipe.generate([Segment("audio", path=str(song), start=0, end=4)])


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(UDEError, match="model bundle .*nothing does not exist") as e:
        UDEPipeline.load(tmp_path / "nothing")
    assert "\n" not in str(e.value)
