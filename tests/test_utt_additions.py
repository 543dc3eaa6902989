"""The UTT's config additions: retrieved clips, a music segment's prompt, beat slots."""

import numpy as np
import pytest
import torch

from ude_core.conditions.retrieval import RetrievalIndex, sentence_embedding
from ude_core.models.config import UTTConfig
from ude_core.models.utt import BEAT_DIMS, UTT, audio_slots, beat_slots

K, W = 32, 32


def utt(**kw):
    torch.manual_seed(3)
    cfg = UTTConfig(width=W, heads=4, layers=2, block_size=24, max_cond_len=64, noise_dim=8, dropout=0.0, **kw)
    return UTT(cfg, codebook_size=K, cond_dim=W).eval()


def condition(b=2, length=6):
    g = torch.Generator().manual_seed(0)
    return torch.randn(b, W, generator=g), torch.randn(b, length, W, generator=g), torch.ones(b, length, dtype=bool)


def retrieved(b=2, k=2, r=5):
    tokens = torch.randint(0, K, (b, k, r), generator=torch.Generator().manual_seed(1))
    mask = torch.ones(b, k, r, dtype=bool)
    mask[1, 1, 3:] = False
    return tokens, mask


def test_retrieved_clips_reach_the_first_logit_and_a_masked_retrieval_is_none():
    model = utt(retrieval=2, retrieval_tokens=5)
    glob, seq, mask = condition()
    tokens = torch.randint(0, K, (2, 6), generator=torch.Generator().manual_seed(2))
    z = torch.zeros(2, 8)
    plain = model(glob, seq, mask, tokens, z=z)
    ret = retrieved()
    with_ret = model(glob, seq, mask, tokens, z=z, retrieved=ret)
    assert not torch.allclose(plain[:, 0], with_ret[:, 0], atol=1e-4)
    off = model(glob, seq, mask, tokens, z=z, retrieved=(ret[0], torch.zeros_like(ret[1])))
    assert torch.allclose(off, plain, atol=1e-5)
    other = ret[0].clone()
    other[1, 1, 4] = (other[1, 1, 4] + 1) % K  # a padded retrieved token changes nothing
    assert torch.allclose(model(glob, seq, mask, tokens, z=z, retrieved=(other, ret[1])), with_ret, atol=1e-6)


def test_music_prompt_starts_as_if_absent_and_weight_0_switches_it_off():
    glob, seq, mask = condition()
    tokens = torch.randint(0, K, (2, 6), generator=torch.Generator().manual_seed(2))
    z, prompt = torch.zeros(2, 8), torch.randn(2, W)
    model = utt(audio_prompt=True)
    assert torch.equal(model(glob, seq, mask, tokens, z=z), model(glob, seq, mask, tokens, z=z, prompt=prompt))
    torch.nn.init.normal_(model.prompt_proj.weight, 0.0, 0.5)
    plain = model(glob, seq, mask, tokens, z=z)
    assert not torch.allclose(model(glob, seq, mask, tokens, z=z, prompt=prompt), plain, atol=1e-4)
    cond0, _ = model.condition(glob, seq, mask, z, prompt=prompt, prompt_weight=0.0)
    cond, _ = model.condition(glob, seq, mask, z)
    assert torch.equal(cond0, cond)


def test_cached_sampling_equals_recomputation_with_every_addition():
    model = utt(retrieval=2, retrieval_tokens=5, audio_prompt=True, aligned_audio=True, beat_features=True)
    for proj in (model.prompt_proj, model.slot_proj, model.beat_proj):
        torch.nn.init.normal_(proj.weight, 0.0, 0.5)
    glob, seq, mask = condition()
    slots = torch.randn(2, 20, W + BEAT_DIMS, generator=torch.Generator().manual_seed(4))
    kw = dict(retrieved=retrieved(), prompt=torch.randn(2, W), slots=slots, z=torch.zeros(2, 8))
    outs = [model.sample(glob, seq, mask, 12, generator=torch.Generator().manual_seed(5), use_cache=c, **kw)
            for c in (True, False)]
    assert torch.equal(outs[0], outs[1])
    # the beat columns of the slots matter once their projection is trained
    quiet = dict(kw, slots=torch.cat([slots[..., :W], torch.zeros(2, 20, BEAT_DIMS)], -1))
    assert not torch.allclose(model(glob, seq, mask, outs[0], **kw), model(glob, seq, mask, outs[0], **quiet))


def test_beat_slots_phase_interval_and_flags():
    per, period = 12, 30  # 120 BPM at 60 fps
    column = torch.zeros(1, 480)
    column[0, 7::period] = 1.0
    out = beat_slots(column, per)
    assert out.shape == (1, 40, BEAT_DIMS)
    starts = np.arange(40) * per
    phase = ((starts - 7) % period) / period
    assert np.allclose(out[0, :, 0], np.sin(2 * np.pi * phase), atol=1e-5)
    assert np.allclose(out[0, :, 1], np.cos(2 * np.pi * phase), atol=1e-5)
    flags = [any(b in range(s, s + per) for b in range(7, 480, period)) for s in starts]
    assert np.array_equal(out[0, :, 2].numpy() > 0.5, flags)
    assert np.allclose(out[0, :, 3], period / 60 - 0.5)
    assert torch.equal(beat_slots(torch.zeros(1, 480), per), torch.zeros(1, 40, BEAT_DIMS))  # no beats


def test_audio_slots_append_the_beat_columns():
    seq = torch.randn(1, 48, W)
    beats = torch.randn(1, 4, BEAT_DIMS)
    out = audio_slots(seq, 12, beats)
    assert out.shape == (1, 4, W + BEAT_DIMS)
    assert torch.equal(out[..., W:], beats)


def test_distinct_retrieval_takes_each_slot_from_another_original_clip():
    """A clip and its mirror share descriptions, so they are nearest together; distinct
    retrieval gives the second slot to the next original clip, and repeats a group only
    when no other is left."""
    emb = torch.nn.functional.normalize(torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [0.8, 0.2, 0], [0, 1.0, 0]]), dim=1)
    index = RetrievalIndex(emb, torch.zeros(4, 2, dtype=torch.long), torch.full((4,), 2), torch.tensor([0, 0, 1, 2]))
    q = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]])
    assert sorted(index.nearest(q, 2).tolist()[0]) == [0, 1]  # tied: a clip and its mirror
    assert index.nearest(q, 2, distinct=True).tolist() == [[0, 2], [3, 2]]
    assert index.nearest(q, 3, distinct=True).tolist() == [[0, 2, 3], [3, 2, 0]]
    assert index.nearest(q[:1], 2, torch.tensor([1]), distinct=True).tolist() == [[0, 3]]
    one = RetrievalIndex(emb[:2], torch.zeros(2, 2, dtype=torch.long), torch.full((2,), 2), torch.tensor([0, 0]))
    assert one.nearest(q[:1], 2, distinct=True).tolist() == [[0, 1]]  # one group: its other entry


def test_retrieval_index_excludes_the_querys_own_group_and_round_trips():
    emb = torch.nn.functional.normalize(torch.tensor([[1.0, 0, 0], [0.9, 0.1, 0], [0, 1.0, 0], [0, 0, 1.0]]), dim=1)
    index = RetrievalIndex(emb, torch.arange(12).view(4, 3), torch.tensor([3, 2, 3, 1]), torch.tensor([0, 0, 1, 2]))
    q = torch.tensor([[1.0, 0, 0]])
    assert index.nearest(q, 2).tolist() == [[0, 1]]
    assert index.nearest(q, 2, torch.tensor([0])).tolist() == [[2, 3]]
    tokens, mask = index.gather(torch.tensor([[1, 3]]))
    assert tokens.tolist() == [[[3, 4, 5], [9, 10, 11]]]
    assert mask.tolist() == [[[True, True, False], [True, False, False]]]
    assert not index.gather(torch.tensor([[1, 3]]), torch.tensor([False]))[1].any()
    back = RetrievalIndex.from_stats(index.to_stats())
    assert torch.equal(back.tokens, index.tokens) and torch.allclose(back.embeddings, index.embeddings, atol=1e-3)
    assert RetrievalIndex.from_stats({}) is None
    with pytest.raises(ValueError, match="disagree"):
        RetrievalIndex(emb, torch.zeros(3, 2), torch.zeros(4), torch.zeros(4))


def test_sentence_embedding_is_the_masked_mean_of_unit_length():
    hidden = torch.tensor([[[1.0, 0], [3.0, 4.0], [100.0, 100.0]]])
    out = sentence_embedding(hidden, torch.tensor([[True, True, False]]))
    assert torch.allclose(out, torch.nn.functional.normalize(torch.tensor([[2.0, 2.0]]), dim=1))


# --- through the pipeline ------------------------------------------------------------------
@pytest.fixture(scope="module")
def song(pulse_song):
    return pulse_song(6.0)


def bundle_with_additions(path, index=True):
    from dataclasses import replace

    from ude_core.models.bundle import build_modules, default_stats, save_bundle
    from ude_core.models.config import default_config

    cfg = default_config()
    cfg = replace(cfg, utt=replace(cfg.utt, retrieval=2, retrieval_tokens=10, audio_prompt=True,
                                   aligned_audio=True, beat_features=True))
    torch.manual_seed(0)
    modules = build_modules(cfg)
    for name in ("prompt_proj", "beat_proj"):  # as trained: not zero
        torch.nn.init.normal_(getattr(modules["utt"], name).weight, 0.0, 0.2)
    stats = default_stats(cfg)
    if index:
        emb = torch.nn.functional.normalize(torch.randn(6, cfg.text_dim), dim=1)
        stats.update(RetrievalIndex(emb, torch.randint(0, 512, (6, 10)), torch.full((6,), 10),
                                    torch.arange(6)).to_stats())
    return save_bundle(path, cfg, modules, stats, "test")


def test_pipeline_uses_retrieval_and_a_music_prompt(tmp_path, song, monkeypatch):
    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import UDEPipeline
    from ude_core.models import utt as utt_module

    pipe = UDEPipeline.load(bundle_with_additions(tmp_path / "m"))
    seen = []
    real = utt_module.UTT.condition

    def spy(self, *a, **kw):
        out = real(self, *a, **kw)
        seen.append((out[1].shape[1], "prompt" in kw and kw["prompt"] is not None))
        return out

    monkeypatch.setattr(utt_module.UTT, "condition", spy)
    [m] = pipe.generate([Segment("text", prompt="a person bows", seconds=2.0)], Options(cleanup=False))
    assert m.num_frames == 40
    assert seen[-1][0] > 2 * 10  # the condition holds the 2 retrieved clips of 10 tokens
    music = Segment("audio", path=str(song), prompt="a person walks to the beat")
    a = pipe.generate([music], Options(cleanup=False, beat_sync=False))[0]
    b = pipe.generate([music], Options(cleanup=False, beat_sync=False, prompt_weight=0.0))[0]
    assert any(p for _, p in seen)
    assert not np.array_equal(a.tokens, b.tokens)  # the prompt steers the tokens
    plain = pipe.generate([Segment("audio", path=str(song))], Options(cleanup=False, beat_sync=False))[0]
    assert np.array_equal(plain.tokens, b.tokens)  # weight 0 is no prompt


def test_missing_index_and_a_prompt_the_model_cannot_take_are_clear_errors(tmp_path, song):
    from ude_core.errors import UDEError
    from ude_core.inference.job import Segment
    from ude_core.inference.pipeline import UDEPipeline
    from ude_core.models.bundle import init_bundle
    from ude_core.models.config import default_config

    with pytest.raises(UDEError, match="no retrieval index"):
        UDEPipeline.load(bundle_with_additions(tmp_path / "m", index=False))
    plain = UDEPipeline.load(init_bundle(tmp_path / "plain", default_config()))
    with pytest.raises(UDEError, match="cannot take a prompt on a music segment"):
        plain.generate([Segment("audio", path=str(song), prompt="dances")])


def test_long_music_with_a_prompt_samples_the_same_tokens_cached_and_recomputed(tmp_path):
    """Past one 8 s window the music's windows are encoded in batches: the prompt, the
    retrieved clips and the beat slots must reach each of them as they do uncached."""
    import soundfile as sf

    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import UDEPipeline

    sr = 22050
    t = np.arange(int(sr * 12)) / sr
    sf.write(tmp_path / "long.wav", 0.3 * np.sin(2 * np.pi * 330 * t) * (np.sin(2 * np.pi * 2.2 * t) > 0.6), sr)
    pipe = UDEPipeline.load(bundle_with_additions(tmp_path / "m"))
    seg = Segment("audio", path=str(tmp_path / "long.wav"), prompt="a person dances happily")
    opts = Options(cleanup=False, beat_sync=False, audio_hop=4, seed=3)
    fast = pipe.generate([seg], opts)[0].tokens
    pipe.recompute = True
    slow = pipe.generate([seg], opts)[0].tokens
    assert len(fast) == 60 and np.array_equal(fast, slow)
