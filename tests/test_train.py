"""`ude train`: the three stages on a tiny model and a tiny synthetic dataset, checkpoints,
resuming, the bundle they build, stopping cleanly, and a real two-process gloo run."""

import csv
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ude_research.train import train as T
from ude_research.train.options import EXIT_STOPPED, TrainOptions, recipe
from ude_research.train.vq_stage import VQStage
from ude_core.models.bundle import load_bundle
from ude_core.models.config import DMDConfig, MATEConfig, UTTConfig, VQConfig, default_config
from ude_research.data.dataset import Clip, MotionDataset
from ude_core.errors import UDEError
from ude_core.motion.features import encode
from ude_core.motion.motion import Motion

TEXTS = ["a person walks forward", "someone waves with the left hand", "a man jumps up and down",
         "a person turns around slowly", "somebody kicks with the right leg", "a dancer spins"]
REPO = Path(__file__).resolve().parent.parent


def tiny_config():
    return dataclasses.replace(
        default_config(), name="tiny", window_frames=64,
        vq=VQConfig(codebook_size=32, code_dim=32, width=32, depth=1, dec_layers=1, dec_heads=2, dec_ff=64,
                    restart_pool=256),
        mate=MATEConfig(width=32, heads=2, ff=64, layers=1, max_len=256, dropout=0.0),
        utt=UTTConfig(width=32, heads=2, layers=2, block_size=64, max_cond_len=256, noise_dim=8, dropout=0.0,
                      disc_width=32, disc_heads=2, disc_layers=1),
        dmd=DMDConfig(width=32, heads=2, ff=64, enc_layers=1, dec_layers=1, num_steps=100, sample_steps=5,
                      dropout=0.0, prediction="v", frame_condition=True))


def make_dataset(root, n_train=8, n_val=2, seed=0):
    """Smooth random motion; every other clip has (random) music features, most have texts."""
    rng = np.random.default_rng(seed)
    clips, motion, audio = [], [], []
    row = arow = 0
    for i in range(n_train + n_val):
        n = int(rng.integers(40, 200)) if i else 30  # clip 0 is shorter than the 64-frame window
        t = np.arange(n)[:, None, None] / 20.0
        poses = 0.3 * np.sin(2 * np.pi * rng.uniform(0.3, 1.5, (1, 24, 3)) * t + rng.uniform(0, 6.3, (1, 24, 3)))
        trans = np.zeros((n, 3))
        trans[:, 1], trans[:, 2] = 0.9, np.linspace(0, 0.05 * n / 20, n)
        music = i % 2 == 0
        if music:
            audio.append(rng.standard_normal((n * 3, 438)).astype(np.float32))
        texts = [] if i == 2 else [TEXTS[i % 6], TEXTS[(i + 1) % 6]]  # clip 2: music only
        clips.append(Clip(name=f"clip{i}", source="synthetic", split="train" if i < n_train else "val",
                          texts=texts, start=row, length=n, audio_start=arow if music else -1))
        motion.append(encode(Motion(20, trans, poses), "rot6d"))
        row, arow = row + n, arow + (n * 3 if music else 0)
    return MotionDataset.save(root, clips, np.concatenate(motion), np.concatenate(audio))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "set"
    make_dataset(root)
    return root


@pytest.fixture(scope="module")
def config_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "tiny.json"
    path.write_text(json.dumps(tiny_config().to_dict()))
    return path


@pytest.fixture(scope="module")
def minilm():
    from ude_core.conditions import text

    return text.MiniLMEncoder()  # a dependency: its absence is a failure, not a skip


def opts(stage, data, out, **kw):
    base = dict(batch=4, lr=1e-3, warmup=2, val_every=4, ckpt_every=4, log_every=2, progress=False,
                threads=1, window=32 if stage == "vq" else None)
    base.update(kw)
    return TrainOptions(stage, str(data), str(out), **base)


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data, config_file, minilm):
    out = tmp_path_factory.mktemp("model") / "bundle"
    results = {
        "vq": T.train(opts("vq", data, out, config=str(config_file), steps=8)),
        "utt": T.train(opts("utt", data, out, steps=8, adv_start=4, audio_ratio=0.5, balance=0.5,
                            text_encoder=minilm)),
        "dmd": T.train(opts("dmd", data, out, steps=6)),
    }
    return out, results


# --- the stages ---------------------------------------------------------------------------
def test_each_stage_writes_log_checkpoint_and_bundle(trained):
    out, results = trained
    for stage, steps in (("vq", 8), ("utt", 8), ("dmd", 6)):
        assert results[stage]["finished"] and results[stage]["step"] == steps
        d = out / "train" / stage
        state = json.loads((d / "state.json").read_text())
        assert state["step"] == steps and state["finished"] and state["world_size"] == 1
        assert (d / state["model"]).is_file() and (d / state["optim"]).is_file()
        assert len(list(d.glob("model-*"))) == 1  # older checkpoints are removed
        log = rows(d / "log.csv")
        assert [int(r["step"]) for r in log] == list(range(2, steps + 1, 2))
        assert all(float(r["loss"]) > 0 and float(r["lr"]) > 0 for r in log)
        assert log[-1]["time"] and any(r[k] for r in log for k in r if k.startswith("val_"))
    vq_log = rows(out / "train" / "vq" / "log.csv")
    assert 0 < float(vq_log[-1]["usage"]) <= 1 and float(vq_log[-1]["perplexity"]) >= 1
    assert int(vq_log[0]["restarted"]) > 0  # the first batch re-initialises the dead codes
    utt_log = rows(out / "train" / "utt" / "log.csv")
    assert any(r["acc_text"] for r in utt_log) and any(r["acc_audio"] for r in utt_log)
    assert not any(r["adv_g"] for r in utt_log[:2]) and all(r["adv_g"] and r["adv_d"] for r in utt_log[2:])
    tokens = np.load(out / "train" / "tokens.npz")
    assert tokens["table"].shape[1] == 4 and tokens["tokens"].max() < 32

    bundle = load_bundle(out)
    assert set(bundle.modules) == {"vq", "mate", "utt", "dmd", "discriminator"}
    assert bundle.config == tiny_config()
    assert set(bundle.stats) >= {"motion_mean", "motion_std", "audio_mean", "audio_std"}
    assert "placeholder" in bundle.card


def test_bundle_stats_are_the_datasets(trained, data):
    out, _ = trained
    with np.load(Path(data) / "stats.npz") as z:
        np.testing.assert_allclose(load_bundle(out).stats["motion_std"].numpy(), z["motion_std"])


def test_later_stages_keep_the_bundles_statistics(trained, data, tmp_path):
    """A dataset rebuilt since the VQ was trained has other statistics: dmd (and utt) still
    normalise with the bundle's, keep them in the bundle, and the DMD starts at the codebook."""
    out, _ = trained
    shutil.copytree(out, tmp_path / "b", ignore=shutil.ignore_patterns("dmd*", "train"))
    shutil.copytree(data, tmp_path / "d")
    with np.load(Path(data) / "stats.npz") as z:
        np.savez(tmp_path / "d" / "stats.npz", **{k: z[k] * 1.5 for k in z.files})
    before = load_bundle(out).stats
    T.train(opts("dmd", tmp_path / "d", tmp_path / "b", steps=1, warmup=1, lr=1e-12, val_every=0))
    bundle = load_bundle(tmp_path / "b")
    for k in ("motion_mean", "motion_std", "audio_mean", "audio_std"):
        torch.testing.assert_close(bundle.stats[k], before[k], atol=0, rtol=0)
    torch.testing.assert_close(bundle.dmd.tok_emb.weight, bundle.vq.quantizer.codebook, atol=1e-6, rtol=0)


def test_trained_bundle_generates_from_text_and_audio(trained, minilm, tmp_path):
    import soundfile as sf

    from ude_core.inference.pipeline import UDEPipeline

    out, _ = trained
    pipe = UDEPipeline(load_bundle(out), text_encoder=minilm)
    (m,) = pipe.text("a person walks forward", seconds=2.0)
    assert m.num_frames == 40 and np.isfinite(m.poses).all()
    (m,) = pipe.text("a dancer spins", seconds=1.0, decoder="dmd", steps=3)
    assert m.num_frames == 20 and np.isfinite(m.poses).all()
    sr = 22050
    y = 0.3 * np.sin(2 * np.pi * 440 * np.arange(sr * 3) / sr)
    sf.write(tmp_path / "song.wav", y, sr)
    (m,) = pipe.audio(str(tmp_path / "song.wav"))
    assert m.num_frames == 60 and np.isfinite(m.poses).all()


def test_stage_without_its_vq_is_a_clear_error(data, config_file, tmp_path):
    for stage in ("utt", "dmd"):
        with pytest.raises(UDEError, match="needs the trained VQ.*ude train vq") as e:
            T.train(opts(stage, data, tmp_path / "fresh", config=str(config_file), steps=2))
        assert "\n" not in str(e.value)


def test_other_config_on_an_existing_bundle_is_refused(trained, data):
    out, _ = trained
    with pytest.raises(UDEError, match="differs"):
        T.train(opts("dmd", data, out, config="default", steps=2))


# --- resuming -----------------------------------------------------------------------------
def test_resume_continues_the_step_count_and_the_loss_curve(data, config_file, tmp_path):
    kw = dict(config=str(config_file), steps=10, restart_every=3, log_every=1, ckpt_every=100)
    whole = T.train(opts("vq", data, tmp_path / "a", **kw))
    first = T.train(opts("vq", data, tmp_path / "b", stop_after=4, **kw))
    assert not first["finished"] and first["stopped"] == "step budget" and first["step"] == 4
    assert json.loads((tmp_path / "b/train/vq/state.json").read_text())["step"] == 4
    second = T.train(opts("vq", data, tmp_path / "b", **kw))
    assert second["finished"] and second["step"] == 10
    a, b = rows(whole["log"]), rows(second["log"])
    assert [r["step"] for r in b] == [str(i) for i in range(1, 11)]
    # model, optimiser, rng streams and the quantizer's restart state all come back
    for key in ("loss", "rec", "restarted", "usage"):
        np.testing.assert_allclose([float(r[key]) for r in b], [float(r[key]) for r in a], rtol=1e-5, err_msg=key)
    assert float(b[-1]["time"]) >= float(b[3]["time"])

    fresh = T.train(opts("vq", data, tmp_path / "b", fresh=True, **{**kw, "steps": 2}))
    assert fresh["step"] == 2 and [r["step"] for r in rows(fresh["log"])] == ["1", "2"]


def test_utt_resume_matches_an_uninterrupted_run(trained, data, minilm, tmp_path):
    out, _ = trained
    for name in ("a", "b"):
        shutil.copytree(out, tmp_path / name, ignore=shutil.ignore_patterns("utt", "dmd"))
    kw = dict(steps=6, adv_start=2, audio_ratio=0.5, log_every=1, ckpt_every=100, val_every=0, text_encoder=minilm)
    whole = T.train(opts("utt", data, tmp_path / "a", **kw))
    T.train(opts("utt", data, tmp_path / "b", stop_after=3, **kw))
    second = T.train(opts("utt", data, tmp_path / "b", **kw))
    a, b = rows(whole["log"]), rows(second["log"])
    assert [r["step"] for r in b] == [str(i) for i in range(1, 7)]
    np.testing.assert_allclose([float(r["loss"]) for r in b], [float(r["loss"]) for r in a], rtol=1e-4)


def test_a_checkpoint_from_before_a_config_setting_existed_resumes(data, config_file, tmp_path):
    kw = dict(config=str(config_file), steps=3, ckpt_every=100)
    T.train(opts("vq", data, tmp_path, stop_after=1, **kw))
    state = tmp_path / "train/vq/state.json"
    doc = json.loads(state.read_text())
    assert doc["config"]["top_k"] == 0  # the setting's default: absent in an older checkpoint
    del doc["config"]["top_k"]
    state.write_text(json.dumps(doc))
    assert T.train(opts("vq", data, tmp_path, **kw))["step"] == 3
    T.train(opts("vq", data, tmp_path / "b", stop_after=1, **kw))
    state = tmp_path / "b/train/vq/state.json"
    doc = json.loads(state.read_text())
    doc["config"]["top_k"] = 5
    state.write_text(json.dumps(doc))
    with pytest.raises(UDEError, match="made with another config; use --fresh"):
        T.train(opts("vq", data, tmp_path / "b", **kw))


def test_state_keeps_the_recipe_and_a_resume_with_another_is_pointed_out(data, config_file, tmp_path, capsys):
    kw = dict(config=str(config_file), steps=4)
    T.train(opts("vq", data, tmp_path, stop_after=2, **kw))
    state = json.loads((tmp_path / "train/vq/state.json").read_text())
    assert state["recipe"]["balance"] == 0.0 and state["recipe"]["lr"] == 1e-3
    capsys.readouterr()
    T.train(opts("vq", data, tmp_path, balance=0.5, progress=True, **kw))
    assert "other options than the checkpoint's: balance 0.0 -> 0.5" in capsys.readouterr().err
    assert json.loads((tmp_path / "train/vq/state.json").read_text())["recipe"]["balance"] == 0.5


def test_time_limit_and_sigterm_stop_with_a_checkpoint(data, config_file, tmp_path, monkeypatch):
    out = tmp_path / "m"
    code = T.main(["vq", "--data", str(data), "--out", str(out), "--config", str(config_file), "--steps", "50",
                   "--batch", "2", "--window", "32", "--threads", "1", "--time-limit", "1e-6", "--quiet"])
    assert code == EXIT_STOPPED
    state = json.loads((out / "train/vq/state.json").read_text())
    assert state["step"] == 1 and not state["finished"]
    assert (out / "vq.safetensors").is_file()  # the bundle is written even when stopped early

    original = VQStage.train_step

    def terminate_at_step_3(self, step, fresh):
        if step == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return original(self, step, fresh)

    monkeypatch.setattr(VQStage, "train_step", terminate_at_step_3)
    before = signal.getsignal(signal.SIGTERM)
    result = T.train(opts("vq", data, out, config=str(config_file), steps=50, batch=2))
    assert result["stopped"] == "terminated" and result["step"] == 3  # resumed at 1, stopped after step 3
    assert json.loads((out / "train/vq/state.json").read_text())["step"] == 3
    assert signal.getsignal(signal.SIGTERM) == before  # the training's handler is gone again


def test_tiny_overfit_run_cuts_the_loss(data, config_file, minilm, tmp_path):
    """MATE + UTT on two one-window text clips: cross-entropy falls by at least 10x (from ~ln 32)."""
    small = tmp_path / "small"
    ds = MotionDataset.load(data)
    clips = [c for c in ds.clips if c.texts and c.length >= 64][:2]
    frames = np.concatenate([ds.clip_features(c)[:64] for c in clips])
    MotionDataset.save(small, [dataclasses.replace(c, split="train", start=64 * i, length=64, audio_start=-1,
                                                   texts=c.texts[:1]) for i, c in enumerate(clips)], frames, None)
    out = tmp_path / "o"
    T.train(opts("vq", small, out, config=str(config_file), steps=4))
    result = T.train(opts("utt", small, out, steps=100, lr=3e-3, warmup=5, batch=4, adv=False, log_every=5,
                          schedule="constant", text_encoder=minilm))
    log = rows(result["log"])
    first, last = float(log[0]["ce_text"]), float(log[-1]["ce_text"])
    assert first > 2.5 and last < first / 10, (first, last)


# --- CLI and several processes ------------------------------------------------------------
def test_add_train_parser_registers_the_subcommand():
    import argparse

    p = argparse.ArgumentParser()
    T.add_train_parser(p.add_subparsers(dest="command"))
    a = p.parse_args(["train", "utt", "--data", "d", "--out", "o", "--steps", "7", "--no-adv", "--time-limit", "30"])
    o = T.options_from_args(a)
    assert (o.stage, o.data, o.out, o.steps, o.adv, o.time_limit) == ("utt", "d", "o", 7, False, 30.0)
    assert a.func is T.cmd_train


def test_ddp_two_gloo_processes(data, config_file, tmp_path):
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or shutil.which("torchrun")
    if torchrun is None:
        pytest.skip("torchrun is not installed")
    out, probe = tmp_path / "ddp", tmp_path / "probe"
    probe.mkdir()
    driver = tmp_path / "driver.py"
    driver.write_text(textwrap.dedent(f"""
        import torch, torch.distributed as dist
        import ude_research.train.train as T
        save = T.save_checkpoint
        def spy(run, st, step, *a, **k):  # weights of every process at each checkpoint
            total = sum(float(p.double().sum()) for m in st.modules.values() for p in m.parameters())
            open(f"{probe}/{{run.opts.stage}}-{{step}}-rank{{run.dist.rank}}", "w").write(repr(total))
            return save(run, st, step, *a, **k)
        T.save_checkpoint = spy

        class Words:  # stands in for MiniLM, whose import would dominate this test's time
            id, dim = "minilm-l6-v2", 384
            def to(self, device):
                return self
            def encode(self, texts):
                g = torch.Generator().manual_seed(sum(map(ord, "".join(texts))))
                return torch.randn(len(texts), 5, 384, generator=g), torch.ones(len(texts), 5, dtype=torch.bool)

        kw = dict(batch=2, lr=1e-3, warmup=1, val_every=2, ckpt_every=2, log_every=1, progress=False, threads=1)
        T.train(T.TrainOptions("vq", {str(data)!r}, {str(out)!r}, config={str(config_file)!r}, steps=4,
                               window=32, restart_every=2, **kw))
        T.train(T.TrainOptions("utt", {str(data)!r}, {str(out)!r}, steps=4, adv_start=2, audio_ratio=0.5,
                               text_encoder=Words(), **kw))
        T.train(T.TrainOptions("dmd", {str(data)!r}, {str(out)!r}, steps=2, **kw))
        assert dist.is_initialized()  # set up by the first train() call, kept for the others
    """))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([torchrun, "--standalone", "--nproc_per_node", "2", str(driver)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for stage, steps in (("vq", 4), ("utt", 4), ("dmd", 2)):
        state = json.loads((out / "train" / stage / "state.json").read_text())
        assert state["world_size"] == 2 and state["step"] == steps and state["finished"]
        assert state["numpy_rng"][0] != state["numpy_rng"][1]  # each process draws its own windows
        for step in range(2, steps + 1, 2):
            r0, r1 = ((probe / f"{stage}-{step}-rank{r}").read_text() for r in (0, 1))
            assert r0 == r1, f"{stage} step {step}: processes hold different weights"
        assert [int(r["step"]) for r in rows(out / "train" / stage / "log.csv")] == list(range(1, steps + 1))
    utt = rows(out / "train" / "utt" / "log.csv")  # steps 1, 2, 4 draw text, step 3 music, all with adv
    assert utt[0]["ce_text"] and utt[2]["ce_audio"] and utt[2]["adv_g"] and utt[3]["adv_d"]
    assert set(load_bundle(out).modules) == {"vq", "mate", "utt", "dmd", "discriminator"}


# --- fine-tuning ----------------------------------------------------------------------------
def test_init_starts_a_fresh_stage_from_another_bundles_weights(trained, data, minilm, tmp_path):
    from safetensors.torch import load_file

    from ude_core.models.bundle import init_bundle

    out, _ = trained
    shutil.copytree(out, tmp_path / "ft", ignore=shutil.ignore_patterns("utt*", "mate*", "train"))
    kw = dict(steps=1, warmup=1, lr=1e-12, audio_ratio=0.5, val_every=0, adv=False, text_encoder=minilm)
    T.train(opts("utt", data, tmp_path / "ft", init=str(out), **kw))
    before, after = load_file(str(out / "utt.safetensors")), load_file(str(tmp_path / "ft/utt.safetensors"))
    assert before.keys() == after.keys()
    for k in before:
        torch.testing.assert_close(after[k], before[k], atol=1e-6, rtol=0)

    other = tiny_config()
    other = dataclasses.replace(other, utt=dataclasses.replace(other.utt, width=64))
    init_bundle(tmp_path / "other", other, modules=("mate", "utt"))
    with pytest.raises(UDEError, match="does not fit"):
        T.train(opts("utt", data, tmp_path / "ft", init=str(tmp_path / "other"), fresh=True, **kw))


def test_vq_fine_tune_keeps_the_codebook_and_the_statistics(trained, data, config_file, tmp_path):
    """--init for the VQ: no dead-code restart after the first batch (a trained codebook's
    codes mostly go unused in one batch) and the init bundle's normalisation."""
    from safetensors.torch import load_file

    out, _ = trained
    shutil.copytree(data, tmp_path / "d")
    with np.load(Path(data) / "stats.npz") as z:
        np.savez(tmp_path / "d" / "stats.npz", **{k: z[k] * 1.5 for k in z.files})
    r = T.train(opts("vq", tmp_path / "d", tmp_path / "ft", config=str(config_file), init=str(out), steps=1,
                     warmup=1, lr=1e-12, val_every=0, restart_every=0))
    assert r["finished"]
    before, after = load_file(str(out / "vq.safetensors")), load_file(str(tmp_path / "ft/vq.safetensors"))
    torch.testing.assert_close(after["quantizer.codebook"], before["quantizer.codebook"], atol=1e-6, rtol=0)
    want, got = load_bundle(out).stats, load_bundle(tmp_path / "ft").stats
    for k in ("motion_mean", "motion_std"):
        torch.testing.assert_close(got[k], want[k], atol=0, rtol=0)


def test_utt_with_retrieval_music_prompts_and_beats_ships_its_index(trained, data, minilm, tmp_path):
    """The UTT's additions fine-tune from a plain bundle, the retrieval index lands in the
    bundle's stats (and survives a later DMD stage), and the bundle generates with them."""
    import soundfile as sf

    from ude_core.conditions.retrieval import RetrievalIndex
    from ude_core.inference.job import Segment
    from ude_core.inference.pipeline import UDEPipeline
    from ude_research.train.utt_stage import RETRIEVAL_MIN_TOKENS

    out, _ = trained
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, utt=dataclasses.replace(cfg.utt, retrieval=2, retrieval_tokens=8, audio_prompt=True,
                                                           aligned_audio=True, beat_features=True))
    ft = tmp_path / "ft"
    shutil.copytree(out, ft, ignore=shutil.ignore_patterns("utt*", "mate*", "train", "config.json"))
    (ft / "config.json").write_text(json.dumps({"format": "ude-bundle", "format_version": 1, "config": cfg.to_dict()}))
    T.train(opts("utt", data, ft, init=str(out), steps=4, audio_ratio=0.5, adv=False, text_encoder=minilm))
    T.train(opts("dmd", data, ft, steps=2))
    bundle = load_bundle(ft)
    index = RetrievalIndex.from_stats(bundle.stats)
    ds = MotionDataset.load(data)
    plain = [ds.clips.index(c) for c in ds.split("train") if c.texts and not c.has_audio]
    entries = [ci for ci in plain if ds.clips[ci].length // cfg.downsample >= RETRIEVAL_MIN_TOKENS]
    assert index is not None and len(index.embeddings) == len(entries)
    assert int(index.lengths.max()) <= 8 and int(index.tokens.max()) < cfg.codebook_size
    with np.load(ft / "train" / "tokens.npz") as z:  # each entry: its clip's middle window
        table, flat = z["table"], z["tokens"]
    assert any((table[:, 0] == ci).sum() > 2 for ci in entries)  # clips longer than a window
    for k, ci in enumerate(entries):
        rows = np.flatnonzero(table[:, 0] == ci)
        _, _, at, n = table[rows[len(rows) // 2]]
        assert index.tokens[k, :index.lengths[k]].tolist() == flat[at:at + n][:8].tolist()
    pipe = UDEPipeline(bundle, text_encoder=minilm)
    (m,) = pipe.text("a person walks forward", seconds=2.0)
    assert m.num_frames == 40 and np.isfinite(m.poses).all()
    sr = 22050
    y = 0.3 * np.sin(2 * np.pi * 440 * np.arange(sr * 3) / sr) * (np.arange(sr * 3) % (sr // 2) < 2000)
    sf.write(tmp_path / "song.wav", y, sr)
    (m,) = pipe.generate([Segment("audio", path=str(tmp_path / "song.wav"), prompt="a person walks to the beat")])
    assert m.num_frames == 60 and np.isfinite(m.poses).all()


def test_text_windows_skip_warped_music_pairings_but_dance(data, config_file, minilm, tmp_path, monkeypatch):
    """A pairing is its clip warped to a song's tempo: its text no longer tells its pace, so
    only dance pairings (and clips as captured) feed text windows; music windows take all.
    A clip under 1.6 s feeds no text window."""
    from ude_research.train.utt_stage import UTTStage

    shutil.copytree(data, tmp_path / "d")
    meta = json.loads((tmp_path / "d/clips.json").read_text())
    for c in meta["clips"]:
        if c["name"] == "clip4":  # a clip with music and texts
            c["tags"] = {"content": "dance-short"}
    short = next(c for c in meta["clips"] if c["texts"] and c["audio_start"] == -1 and c["split"] == "train")
    short["length"] = 28  # 7 tokens: under TEXT_MIN_TOKENS
    (tmp_path / "d/clips.json").write_text(json.dumps(meta))
    out = tmp_path / "m"
    T.train(opts("vq", tmp_path / "d", out, config=str(config_file), steps=1))
    pools = {}
    real_init = UTTStage.__init__

    def spy(self, run, vq_key):
        real_init(self, run, vq_key)
        pools.update({k: {run.ds.clips[i].name for i in v} for k, v in self.pools.items()})
    monkeypatch.setattr(UTTStage, "__init__", spy)
    T.train(opts("utt", tmp_path / "d", out, steps=1, adv=False, text_encoder=minilm))
    ds = MotionDataset.load(tmp_path / "d")
    music = {c.name for c in ds.split("train") if c.has_audio}
    captured = {c.name for c in ds.split("train") if c.texts and not c.has_audio}
    assert "clip4" in pools["train", "text"] and not (music - {"clip4"}) & pools["train", "text"]
    assert short["name"] not in pools["train", "text"]
    assert captured - {short["name"]} <= pools["train", "text"] and pools["train", "audio"] == music


def test_a_quarter_of_retrieved_text_windows_see_the_blind_text():
    """Retrieval is by each window's own text; then about TEXT_DROP of the windows that see
    retrieved clips get BLIND_TEXT instead, none without retrieval, none in validation."""
    from types import SimpleNamespace

    from ude_research.train import utt_stage as U

    n, own = 4000, "a person kicks with the left leg"
    seen = {}
    stage = U.UTTStage.__new__(U.UTTStage)
    stage.run = SimpleNamespace(ds=None, dist=SimpleNamespace(device="cpu"), cfg=None,
                                opts=SimpleNamespace(self_retrieval=0.0))
    stage.index = object()
    stage._texts = lambda spans, rng: [own] * len(spans)
    stage._retrieved = lambda texts, ids, keep, own: seen.update(texts=list(texts), keep=keep.copy()) or "retrieved"
    stage.texts = SimpleNamespace(batch=lambda texts, device: (texts, None))
    spans = [(0, 0, 4)] * n
    texts, _, extra = stage.condition("text", list(range(n)), spans, np.random.default_rng(0))
    assert extra["retrieved"] == "retrieved" and seen["texts"] == [own] * n
    blind = np.array([t == U.BLIND_TEXT for t in texts])
    assert not (blind & ~seen["keep"]).any()
    assert abs(blind[seen["keep"]].mean() - U.TEXT_DROP) < 0.03
    texts, _, _ = stage.condition("text", list(range(n)), spans, None)
    assert texts == [own] * n


def test_a_share_of_retrieved_text_windows_see_their_own_clip_first():
    """With --self-retrieval 0.3, in about that share of the windows that see retrieved
    clips the first slot holds the window's own clip as the index holds it (its middle
    window) and the nearest entry moves to the second; the others, windows without
    retrieval and validation never see it."""
    from types import SimpleNamespace

    import torch

    from ude_core.conditions.retrieval import RetrievalIndex
    from ude_research.train import utt_stage as U
    from ude_research.train.tokens import Tokens

    # clip 0 (group 0) has three windows, tokens 10.., 20.., 30..; the index holds clips 1 and 2
    table = np.array([[0, 0, 0, 4], [0, 8, 4, 4], [0, 16, 8, 4], [1, 0, 12, 4], [2, 0, 16, 4]])
    flat = np.concatenate([np.arange(10, 14), np.arange(20, 24), np.arange(30, 34), np.full(4, 7), np.full(4, 8)])
    stage = U.UTTStage.__new__(U.UTTStage)
    stage.tok = Tokens(table, flat, {0: np.arange(3), 1: np.array([3]), 2: np.array([4])})
    utt = SimpleNamespace(retrieval=2, retrieval_tokens=3, retrieval_distinct=True)
    stage.run = SimpleNamespace(ds=None, dist=SimpleNamespace(device="cpu"), cfg=SimpleNamespace(utt=utt),
                                opts=SimpleNamespace(self_retrieval=0.3))
    stage.group = [0, 1, 2]
    stage.index = RetrievalIndex(torch.eye(2), torch.tensor([[7, 7, 7], [8, 8, 8]]), torch.tensor([3, 3]),
                                 torch.tensor([1, 2]))
    stage.texts = SimpleNamespace(sentences=lambda texts: torch.tensor([[1.0, 0.0]] * len(texts)),
                                  batch=lambda texts, device: (texts, None))
    stage._texts = lambda spans, rng: ["a person kicks"] * len(spans)
    n = 4000
    spans = [(0, 0, 4)] * n
    _, _, extra = stage.condition("text", [0] * n, spans, np.random.default_rng(0))
    tokens, mask = extra["retrieved"]
    keep = mask.any(-1).any(-1).numpy()
    own = (tokens[:, 0] == torch.tensor([20, 21, 22])).all(-1).numpy()
    assert abs((~keep).mean() - U.RETRIEVAL_DROP) < 0.02 and not (own & ~keep).any()
    assert abs(own[keep].mean() - 0.3) < 0.03
    assert (tokens[own, 1] == 7).all() and mask[own].all()  # the nearest entry moves one slot on
    plain = keep & ~own
    assert (tokens[plain, 0] == 7).all() and (tokens[plain, 1] == 8).all()
    _, _, extra = stage.condition("text", [0] * 4, spans[:4], None)
    assert (extra["retrieved"][0][:, 0] == 7).all() and extra["retrieved"][1].all()


def test_corrupted_history_swaps_each_window_at_its_own_rate_and_leaves_the_targets():
    import torch

    from ude_research.train.tokens import corrupt_tokens

    tokens = torch.arange(400 * 40).reshape(400, 40) % 7 + 500  # codes no swap can draw
    out = corrupt_tokens(tokens, 0.6, 500, np.random.default_rng(0))
    assert out.shape == tokens.shape and out.dtype == tokens.dtype and tokens.max() < 507
    swapped = (out < 500).float()
    rates = swapped.mean(1)
    assert abs(float(swapped.mean()) - 0.3) < 0.02 and float(rates.max()) < 0.8
    assert float(rates.min()) < 0.05 and float(rates.std()) > 0.12  # a rate per window, not one for all
    assert torch.equal(out[swapped == 0], tokens[swapped == 0])
    assert torch.equal(corrupt_tokens(tokens, 0.0, 500, np.random.default_rng(0)), tokens)


def test_utt_beat_weight_adds_the_beat_loss_on_music_steps(data, config_file, minilm, tmp_path):
    """--beat-weight: music steps log the beat loss and both windows' ratios, text steps
    leave them empty, and the recipe keeps the weight."""
    out = tmp_path / "m"
    T.train(opts("vq", data, out, config=str(config_file), steps=1))
    T.train(opts("utt", data, out, steps=6, adv=False, audio_ratio=0.5, beat_weight=1.0, log_every=1,
                 text_encoder=minilm))
    log = rows(out / "train" / "utt" / "log.csv")
    music = [r for r in log if r["ce_audio"]]
    assert music and all(r["beat"] and float(r["beat"]) >= 0 and 0 < float(r["beat_ratio_real"]) for r in music)
    assert all(not r["beat"] for r in log if r["ce_text"])
    state = json.loads((out / "train" / "utt" / "state.json").read_text())
    assert state["recipe"]["beat_weight"] == 1.0


def test_utt_token_noise_trains_on_a_corrupted_history(data, config_file, minilm, tmp_path, monkeypatch):
    """--token-noise: the UTT is fed a corrupted history, scored against the real tokens,
    validation sees the real history, and the recipe keeps the rate."""
    import torch

    from ude_core.models.utt import UTT

    fed, real_forward = [], UTT.forward

    def spy(self, glob, seq, seq_mask, tokens, *args, history=None, **kw):
        fed.append((self.training, history is not None and not torch.equal(history, tokens)))
        return real_forward(self, glob, seq, seq_mask, tokens, *args, history=history, **kw)

    monkeypatch.setattr(UTT, "forward", spy)
    out = tmp_path / "m"
    T.train(opts("vq", data, out, config=str(config_file), steps=1))
    T.train(opts("utt", data, out, steps=4, adv=False, audio_ratio=0.5, token_noise=0.9, text_encoder=minilm))
    assert any(corrupted for training, corrupted in fed if training)
    assert fed and not any(corrupted for training, corrupted in fed if not training)
    state = json.loads((out / "train" / "utt" / "state.json").read_text())
    assert state["recipe"]["token_noise"] == 0.9 and state["recipe"]["self_retrieval"] == 0.0


@pytest.mark.parametrize("text_rate, music_rate", [(0.9, 0.0), (0.0, 0.5)])
def test_music_token_noise_sets_the_music_windows_rate_alone(data, config_file, minilm, tmp_path, monkeypatch,
                                                             text_rate, music_rate):
    from ude_research.train import utt_stage

    calls, real = [], utt_stage.corrupt_tokens  # (windows, rate): text steps have 4 windows, music 2
    monkeypatch.setattr(utt_stage, "corrupt_tokens",
                        lambda tokens, rate, *a: calls.append((len(tokens), rate)) or real(tokens, rate, *a))
    out = tmp_path / "m"
    T.train(opts("vq", data, out, config=str(config_file), steps=1))
    T.train(opts("utt", data, out, steps=8, adv=False, audio_ratio=0.5, audio_batch=2, log_every=1,
                 token_noise=text_rate, music_token_noise=music_rate, text_encoder=minilm, val_every=100))
    steps = ["audio" if r["ce_audio"] else "text" for r in rows(out / "train" / "utt" / "log.csv")]
    assert {"text", "audio"} <= set(steps)
    want = [(4, text_rate)] * steps.count("text") if text_rate else [(2, music_rate)] * steps.count("audio")
    assert calls == want
    state = json.loads((out / "train" / "utt" / "state.json").read_text())
    assert state["recipe"]["music_token_noise"] == music_rate


@pytest.mark.parametrize("name, value", [("token_noise", 1.5), ("self_retrieval", -0.1), ("audio_ratio", 2.0),
                                         ("music_token_noise", -0.5), ("dance_prompt", 1.2)])
def test_shares_outside_0_to_1_are_refused_before_anything_loads(name, value, tmp_path):
    with pytest.raises(UDEError, match=f"--{name.replace('_', '-')} is a share from 0 to 1, got {value}"):
        T.train(opts("utt", tmp_path / "no-data", tmp_path / "m", **{name: value}))


def test_music_alone_is_only_ever_a_whole_dance():
    from ude_research.train.utt_stage import prompt_share

    def clip(**tags):
        return Clip("c", "bandai", "train", ["t"], 0, 80, audio_start=0, bpm=120.0, tags=tags)

    assert prompt_share(clip(content="walk"), 0.25) == 1.0  # a walk to music is asked for
    assert prompt_share(clip(content="dance-short"), 0.25) == 0.25
    assert prompt_share(clip(stratum="cmu:dance"), 0.5) == 0.5
    assert prompt_share(clip(content="dance-short", legs_held=True), 0.0) == 1.0
    assert "dance_prompt" in recipe(TrainOptions(stage="utt", data="d", out="o"))  # a bundle says its share


def test_music_windows_are_prompted_at_their_share():
    from ude_research.train.utt_stage import prompted

    n = 4000
    texts, shares = ["t"] * n + [""], [0.25] * n + [1.0]
    keep = prompted(texts, shares, np.random.default_rng(0))
    assert abs(keep[:n].mean() - 0.25) < 0.03 and not keep[n]  # a window without text is never prompted
    assert prompted(["t", "t"], [1.0, 0.0], np.random.default_rng(0)).tolist() == [True, False]
    assert prompted(["t", "t"], [1.0, 0.99], None).tolist() == [True, False]  # validation: whole shares only


def test_hold_music_learns_the_init_bundles_own_music_alone(trained, data, minilm, tmp_path):
    """--hold-music: music steps log the KL to the --init bundle's MATE + UTT, which is that
    bundle (nothing to learn at the first step), and which a fine-tune then pulls against."""
    out, _ = trained
    ft = tmp_path / "ft"
    shutil.copytree(out, ft, ignore=shutil.ignore_patterns("utt*", "mate*", "train"))
    kw = dict(audio_ratio=1.0, audio_batch=2, adv=False, log_every=1, val_every=0, text_encoder=minilm,
              hold_music=1.0, init=str(out))
    T.train(opts("utt", data, ft, steps=1, warmup=1, lr=1e-12, **kw))
    (first,) = rows(ft / "train" / "utt" / "log.csv")
    assert float(first["hold"]) == pytest.approx(0.0, abs=1e-5)
    T.train(opts("utt", data, ft, steps=6, warmup=1, lr=3e-2, fresh=True, **kw))
    later = [float(r["hold"]) for r in rows(ft / "train" / "utt" / "log.csv")]
    assert len(later) == 6 and later[-1] > 1e-3
    assert json.loads((ft / "train" / "utt" / "state.json").read_text())["recipe"]["hold_music"] == 1.0
    with pytest.raises(UDEError, match="give --init"):
        T.train(opts("utt", data, ft, steps=1, fresh=True, **{**kw, "init": None}))
    from ude_core.models.bundle import init_bundle

    other = tiny_config()
    init_bundle(tmp_path / "other", dataclasses.replace(other, utt=dataclasses.replace(other.utt, width=64)),
                modules=("mate", "utt"))
    with pytest.raises(UDEError, match="another MATE or UTT"):
        T.train(opts("utt", data, ft, steps=1, fresh=True, **{**kw, "init": str(tmp_path / "other")}))
    with pytest.raises(UDEError, match="--hold-music is a weight of at least 0, got -1"):
        T.train(opts("utt", tmp_path / "no-data", ft, hold_music=-1.0))


def test_kl_to_teacher_is_zero_on_its_own_logits_and_counts_only_the_mask():
    from ude_research.train.hold import kl_to_teacher, take_rows

    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(2, 5, 7, generator=g), torch.randn(2, 5, 7, generator=g)
    mask = torch.zeros(2, 5, dtype=torch.bool)
    mask[0, :3] = True
    assert float(kl_to_teacher(a, a, mask)) == pytest.approx(0.0, abs=1e-6)
    want = torch.nn.functional.kl_div(a[mask].log_softmax(-1), b[mask].log_softmax(-1), log_target=True,
                                      reduction="batchmean")
    assert float(kl_to_teacher(a, b, mask)) == pytest.approx(float(want), rel=1e-5)
    b[1] += 100.0  # outside the mask
    assert float(kl_to_teacher(a, b, mask)) == pytest.approx(float(want), rel=1e-5)
    rows_ = torch.tensor([1])
    assert take_rows(None, rows_) is None
    got = take_rows((a, mask), rows_)
    assert torch.equal(got[0], a[1:]) and torch.equal(got[1], mask[1:])


def test_hold_music_takes_only_the_music_windows_without_a_prompt(trained, data, minilm, tmp_path, monkeypatch):
    """With music prompts, the teacher judges the windows that carry none (the synthetic
    walks to music always carry their text; clip 2 has none), and each step's KL covers
    exactly those."""
    from ude_research.train import utt_stage

    out, _ = trained
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, utt=dataclasses.replace(cfg.utt, audio_prompt=True))
    first = tmp_path / "first"
    shutil.copytree(out, first, ignore=shutil.ignore_patterns("utt*", "mate*", "train", "config.json"))
    (first / "config.json").write_text(json.dumps({"format": "ude-bundle", "format_version": 1,
                                                   "config": cfg.to_dict()}))
    # some text steps: a run on music alone loads no text encoder, so no window has a prompt
    kw = dict(audio_ratio=0.8, audio_batch=4, adv=False, val_every=0, text_encoder=minilm)
    T.train(opts("utt", data, first, init=str(out), steps=1, **kw))

    unprompted, judged = [], []
    real_condition, real_kl = utt_stage.UTTStage.condition, utt_stage.kl_to_teacher

    def condition(self, modality, rows, spans, rng):
        feats, mask, extra = real_condition(self, modality, rows, spans, rng)
        if modality == "audio":
            weight = extra["prompt"][2][:, 0] if "prompt" in extra else torch.zeros(len(rows))
            unprompted.append(int((weight == 0).sum()))
        return feats, mask, extra

    monkeypatch.setattr(utt_stage.UTTStage, "condition", condition)
    monkeypatch.setattr(utt_stage, "kl_to_teacher", lambda logits, *a: judged.append(len(logits)) or real_kl(logits, *a))
    second = tmp_path / "second"
    shutil.copytree(first, second, ignore=shutil.ignore_patterns("train"))
    T.train(opts("utt", data, second, init=str(first), steps=10, hold_music=1.0, **kw))
    assert any(unprompted) and any(n < 4 for n in unprompted)  # both kinds of window were drawn
    assert judged == [n for n in unprompted if n]
