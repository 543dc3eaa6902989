"""The beat reward on the UTT's own draws: the score (BAS over the random-beat control), the
advantages within a window's draws, the REINFORCE loss, the cached teacher-forced logits it
trains through, and the UTT stage taking it (and the beat loss on the draws)."""

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ude_core.errors import UDEError
from ude_research.train.beat_reward import MIN_BEATS, advantages, policy_loss, sample_reward

FPS = 20


def pulsing(frames: int, dips) -> np.ndarray:
    """(frames, 24, 3) joints walking along x whose speed drops to a tenth at `dips` (frames)."""
    t = np.arange(frames)
    speed = np.ones(frames)
    for d in dips:
        speed -= 0.9 * np.exp(-0.5 * ((t - d) / 1.5) ** 2)
    x = np.cumsum(speed) * 0.05
    joints = np.zeros((frames, 24, 3))
    joints[..., 0] = x[:, None] + np.linspace(0, 1, 24)[None]
    return joints


def test_the_reward_is_high_on_the_beat_and_low_off_it():
    rng = np.random.default_rng(0)
    beats = np.arange(5, 160, 10.0)  # 120 BPM at 20 fps
    on = sample_reward(pulsing(160, beats), FPS, beats, rng)
    off = sample_reward(pulsing(160, beats + 5), FPS, beats, rng)  # half a beat late
    assert on > 0.4 and off < 0.05 and on - off > 0.4
    assert sample_reward(pulsing(160, beats), FPS, beats[:MIN_BEATS - 1], rng) is None
    assert sample_reward(pulsing(160, beats), FPS, beats + 400, rng) is None  # beats after the window


def test_advantages_compare_each_draw_with_its_own_windows_draws():
    a = advantages([1.0, 2.0, 3.0, None, 5.0, 5.0, 5.0, 5.0, 7.0, None, None, None], 4)
    assert a[3] == 0 and a[1] == 0 and a[0] == -a[2] and a[2] > 0
    assert np.all(a[4:8] == 0)  # a window whose draws score alike teaches nothing
    assert np.all(a[8:] == 0)  # one scored draw has nothing to compare with
    assert float(np.std(a[[0, 1, 2, 4, 5, 6, 7]])) == pytest.approx(1.0, rel=1e-2)


def test_the_policy_loss_favours_the_draws_with_a_positive_advantage():
    tokens = torch.tensor([[0, 1], [2, 2]])
    mask = torch.tensor([[True, True], [True, False]])

    def step(adv):
        logits = torch.zeros(2, 2, 3, requires_grad=True)
        policy_loss(logits, tokens, mask, torch.tensor(adv)).backward()
        return -logits.grad  # the direction a descent step moves the logits

    g = step([1.0, -1.0])
    assert g[0, 0, 0] > 0 and g[0, 1, 1] > 0  # the favoured draw's tokens gain
    assert g[1, 0, 2] < 0  # the other's lose
    assert torch.all(g[1, 1] == 0)  # padding counts for nothing
    assert torch.all(step([0.0, 0.0]) == 0)


def test_forward_after_gives_the_teacher_forced_logits():
    from test_mate_utt import K, aligned_utt, condition

    glob, seq, mask = condition(length=12)
    slots = torch.randn(2, 10, 32, generator=torch.Generator().manual_seed(2))
    tokens = torch.randint(0, K, (2, 10), generator=torch.Generator().manual_seed(1))
    utt, z = aligned_utt(), torch.randn(2, 8) * 0.1
    want = utt(glob, seq, mask, tokens, z=z, slots=slots)
    caches, cond_mask = utt.condition_cache(glob, seq, mask, z)
    rep = torch.tensor([0, 0, 1])  # one condition serving several sequences
    got = utt.forward_after([tuple(t[rep] for t in c) for c in caches], cond_mask[rep], tokens[rep], slots[rep])
    assert torch.allclose(got, want[rep], atol=1e-5)


def test_the_utt_stage_rewards_its_own_draws(tmp_path, monkeypatch):
    """--beat-reward: music steps draw each window REWARD_SAMPLES times with the config's
    top-k, log the reward and (with --hold-music) the draws' KL to the --init bundle, which
    is that bundle at the first step; the recipe keeps the weight. --beat-draws takes the
    beat loss on the same draws."""
    from test_train import make_dataset, opts, rows, tiny_config
    from ude_core.conditions import text
    from ude_core.models.utt import UTT
    from ude_research.train import train as T
    from ude_research.train.beat_reward import REWARD_SAMPLES

    data, out = tmp_path / "data", tmp_path / "m"
    make_dataset(data)
    (tmp_path / "c.json").write_text(json.dumps(tiny_config().to_dict()))
    minilm = text.MiniLMEncoder()
    assert T.train(opts("vq", data, out, config=str(tmp_path / "c.json"), steps=2))["finished"]
    assert T.train(opts("utt", data, out, steps=2, adv=False, text_encoder=minilm))["finished"]
    ft = tmp_path / "ft"
    shutil.copytree(out, ft, ignore=shutil.ignore_patterns("utt*", "mate*", "train"))
    shutil.copytree(out / "train", ft / "train", ignore=shutil.ignore_patterns("utt"))
    draws, real = [], UTT.sample_after

    def spy(self, caches, cond_mask, num_tokens, **kw):
        draws.append((cond_mask.shape[0], kw.get("top_k")))
        return real(self, caches, cond_mask, num_tokens, **kw)

    monkeypatch.setattr(UTT, "sample_after", spy)
    kw = dict(audio_ratio=1.0, audio_batch=2, adv=False, log_every=1, val_every=0, text_encoder=minilm,
              hold_music=1.0, beat_reward=1.0, init=str(out))
    assert T.train(opts("utt", data, ft, steps=1, warmup=1, lr=1e-12, **kw))["finished"]
    assert draws == [(2 * REWARD_SAMPLES, tiny_config().top_k or None)]
    (first,) = rows(ft / "train" / "utt" / "log.csv")
    assert float(first["reward_kl"]) == pytest.approx(0.0, abs=1e-5)
    assert first["reward"] != "" and first["reward_pg"] != ""
    assert json.loads((ft / "train" / "utt" / "state.json").read_text())["recipe"]["beat_reward"] == 1.0
    with pytest.raises(UDEError, match="--beat-reward is a weight of at least 0, got -1"):
        T.train(opts("utt", tmp_path / "no-data", ft, beat_reward=-1.0))

    # --beat-draws: the beat loss on those draws, not on teacher-forced windows
    draws.clear()
    kw.update(beat_reward=0.0, beat_weight=1.0, beat_draws=True)
    assert T.train(opts("utt", data, ft, steps=2, fresh=True, **kw))["finished"]
    assert len(draws) == 2
    logged = rows(ft / "train" / "utt" / "log.csv")
    assert all(r["beat_ratio"] != "" and r["reward"] == "" for r in logged)
    with pytest.raises(UDEError, match="give --beat-weight too"):
        T.train(opts("utt", data, ft, steps=1, fresh=True, **{**kw, "beat_weight": 0.0}))
