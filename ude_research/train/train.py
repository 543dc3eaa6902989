"""Training: `ude train vq|utt|dmd --data DATASET --out BUNDLE`, one stage per call.

Stages, in order (utt and dmd need the trained VQ of the same bundle):

- vq:  MQ on random windows (64 frames by default), loss rec + vel + codebook + commit,
       dead codes restarted after the first batch and every `restart_every` steps.
- utt: MATE + UTT by teacher forcing on the VQ tokens of text clips and of music clips
       (12 audio frames per token), then, after a warm-up, with the conditional PatchGAN
       discriminator: straight-through Gumbel-softmax of the logits -> VQ.decode_soft ->
       discriminator(motion, global embedding), weight config.utt.adv_weight.
- dmd: the diffusion decoder on (tokens, frames) windows, MSE on epsilon, x0 or v (the
       config's dmd.prediction) plus dmd.vel_weight times the velocity term; its token
       embedding starts at the VQ's codebook.

Files under --out (a bundle, bundle.py's format, plus training state):

    config.json, *.safetensors, stats.safetensors, MODEL_CARD.md   the bundle
    train/tokens.npz            VQ tokens of every window, keyed by dataset + VQ hash
    train/MODEL_CARD.md         the card last given with --card
    train/<stage>/state.json    step, elapsed time, rng states, recipe, names of the two files below
    train/<stage>/model-<step>.safetensors   weights of the stage's modules
    train/<stage>/optim-<step>.pt            optimiser states (torch.save; read back with
                                             weights_only=True, so never unpickled code)
    train/<stage>/log.csv       step, time, lr, losses (and codebook usage, token accuracy,
                                validation numbers when measured)

A stage resumes from its checkpoint unless --fresh is given. Checkpoints are written
every --ckpt-every steps, when --time-limit is reached and on Ctrl-C/SIGTERM; state.json
is replaced last, so an interrupted write leaves the previous checkpoint in force. At the
end of every run the stage's modules are written into the bundle, keeping the others.

Tokens for utt/dmd come from windows cut at every `token_stride` tokens of each clip,
each turned to face +Z at its first frame before encoding (as MotionDataset.sample does
for the VQ), so a cached window starts the way generation starts.

Under `torchrun --nproc_per_node N` (WORLD_SIZE > 1) every process trains on its own
random windows (--batch is per process) through DistributedDataParallel, gloo on CPU and
nccl on GPU; rank 0 alone logs, saves and shows the progress bar.

Cost of the default config, one CPU core (seconds of CPU per step, batch 32 unless said):
vq 0.4 (64-frame windows); utt text 0.45, or 1.65 with the adversarial loss (the VQ
decoder's backward at 160 frames and the discriminator); utt music 3.3 for batch 8 (0.4 s
a window: the MATE condition is 481 positions), 17 for batch 32; dmd 1.5 (160 frames).
Hence --audio-batch.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError
from ude_research.train.checkpoints import Log, init_from, load_checkpoint, save_checkpoint
from ude_research.train.dmd_stage import DMDStage
from ude_research.train.options import EXIT_STOPPED, STAGE_LR, STAGES, VQ_WINDOW, TrainOptions, lr_at
from ude_research.train.run import (Dist, Meter, Run, Stopper, dataset_key, export_stage, model_card,
                                    resolve_config, say, use_bundle_stats, weights_key)
from ude_research.train.utt_stage import UTTStage
from ude_research.train.vq_stage import VQStage


def train(opts: TrainOptions) -> dict:
    """Run one stage (what `ude train` calls). Returns {"step", "finished", "stopped", "out", "log"}."""
    import torch

    from ude_research.data.dataset import MotionDataset

    t_start = time.monotonic()
    if opts.stage not in STAGES:
        raise UDEError(f"unknown training stage {opts.stage!r} (choose {', '.join(STAGES)})")
    for name in ("steps", "batch", "log_every"):
        if getattr(opts, name) < 1:
            raise UDEError(f"--{name.replace('_', '-')} must be at least 1")
    for name in ("audio_ratio", "self_retrieval", "token_noise", "music_token_noise", "dance_prompt"):
        if getattr(opts, name) is not None and not 0 <= getattr(opts, name) <= 1:
            raise UDEError(f"--{name.replace('_', '-')} is a share from 0 to 1, got {getattr(opts, name)}")
    for name in ("hold_music", "beat_reward"):
        if not getattr(opts, name) >= 0:
            raise UDEError(f"--{name.replace('_', '-')} is a weight of at least 0, got {getattr(opts, name)}")
    if opts.schedule not in ("cosine", "step", "constant"):
        raise UDEError(f"--schedule must be cosine, step or constant, got {opts.schedule!r}")
    if opts.threads:
        torch.set_num_threads(int(opts.threads))
    out = Path(opts.out)
    if not out.parent.is_dir():
        raise UDEError(f"--out {out}: folder {out.parent} does not exist")
    if out.exists() and not out.is_dir():
        raise UDEError(f"--out {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "config.json").is_file() \
            and not (out / "train").is_dir():
        raise UDEError(f"--out {out} is a non-empty folder that is not a model bundle")
    ds = MotionDataset.load(opts.data)
    cfg = resolve_config(opts, ds, out)

    vq_key = None
    if opts.stage in ("utt", "dmd"):
        if not (out / "vq.safetensors").is_file():
            raise UDEError(f"stage {opts.stage} needs the trained VQ in {out} (no vq.safetensors there): "
                           f"run `ude train vq --data {opts.data} --out {out}` first")
        vq_key = weights_key(out / "vq.safetensors")
        use_bundle_stats(ds, out)
    elif opts.init:
        use_bundle_stats(ds, Path(opts.init))  # a VQ fine-tuned on the frames it was trained on

    dist = Dist(opts.device)
    stage_dir = out / "train" / opts.stage
    if dist.main:
        stage_dir.mkdir(parents=True, exist_ok=True)
        if opts.fresh:
            for f in list(stage_dir.glob("*.safetensors")) + list(stage_dir.glob("*.pt")) + \
                    [stage_dir / "state.json", stage_dir / "log.csv"]:
                f.unlink(missing_ok=True)
    dist.barrier()
    window = opts.window or (VQ_WINDOW if opts.stage == "vq" else cfg.window_frames)
    run = Run(opts, dist, ds, cfg, out, stage_dir, window, opts.lr or STAGE_LR[opts.stage],
               np.random.default_rng((opts.seed, dist.rank)), dataset_key(Path(opts.data), ds.stats))
    card = model_card(run)
    st = (VQStage(run) if opts.stage == "vq" else UTTStage(run, vq_key) if opts.stage == "utt"
          else DMDStage(run, vq_key))
    torch.manual_seed(opts.seed * 1000 + dist.rank)  # dropout and noise differ per process
    extra = {"vq": vq_key} if vq_key else {}
    resume = (stage_dir / "state.json").is_file()
    step, elapsed0 = load_checkpoint(run, st, extra) if resume else (0, 0.0)
    loaded = init_from(run, st, opts.init) if opts.init and not resume else False
    # fresh: the modules hold their random initialisation, so e.g. a new codebook's unused
    # codes are revived after the first batch; a codebook given by --init has earned its
    # codes, and one batch leaves most of them unused
    fresh_start = not resume and not loaded
    log = Log(stage_dir / "log.csv", opts.stage, step if resume else None, dist.main)
    say(run, f"{'resuming at' if resume else 'starting'} step {step} of {opts.steps}: batch {opts.batch} "
              f"x {window} frames, {dist.world} process(es) on {dist.device}")
    try:
        result = _loop(run, st, log, step, elapsed0, fresh_start, t_start, extra)
    finally:
        log.close()
    if dist.main:
        export_stage(run, st.export(), card, st.export_stats() if hasattr(st, "export_stats") else None)
    dist.barrier()
    status = "finished" if result["finished"] else \
        f"stopped ({result['stopped']}; the same command resumes)"
    say(run, f"{status} at step {result['step']}; bundle {out}, log {stage_dir / 'log.csv'}")
    return {**result, "out": str(out), "log": str(stage_dir / "log.csv")}


def _loop(run, st, log, step: int, elapsed0: float, fresh_start: bool, t_start: float, extra: dict) -> dict:
    from tqdm import tqdm

    opts, d = run.opts, run.dist
    optimizers = list(st.optimizers.values())
    meter = Meter()
    limit = opts.time_limit * 60 if opts.time_limit else None
    tty = sys.stderr.isatty()
    bar = tqdm(total=opts.steps, initial=min(step, opts.steps), desc=f"train {opts.stage}", unit="step",
               file=sys.stderr, disable=not (d.main and opts.progress), dynamic_ncols=True,
               mininterval=0.5 if tty else 30.0)
    t_loop = time.monotonic()
    step_time, stopped, first = 0.0, None, step
    with Stopper() as stopper:
        while step < opts.steps:
            t0 = time.monotonic()
            lr = lr_at(step, run.lr, opts.warmup, opts.steps, opts.schedule)
            for o in optimizers:
                for g in o.param_groups:
                    g["lr"] = lr
            metrics = st.train_step(step, fresh_start)
            step += 1
            meter.add(metrics)
            bar.update(1)
            val_due = opts.val_every > 0 and step % opts.val_every == 0
            if step % opts.log_every == 0 or val_due or step == opts.steps:
                row = {"step": step, "time": elapsed0 + time.monotonic() - t_loop, "lr": lr, **meter.take(),
                       **st.log_extra()}
                if val_due and d.main:
                    row.update(st.validate())
                log.write(row)
                if "loss" in row:
                    bar.set_postfix_str(f"loss {row['loss']:.4g}", refresh=False)
            step_time = 0.8 * step_time + 0.2 * (time.monotonic() - t0) if step_time else time.monotonic() - t0
            over = limit is not None and time.monotonic() - t_start + step_time > limit
            budget = opts.stop_after is not None and step - first >= opts.stop_after
            reason = stopper.reason or ("time limit" if over else "step budget" if budget else None)
            if d.any(reason is not None):
                stopped = reason or "stopped by another process"
            if stopped or (opts.ckpt_every > 0 and step % opts.ckpt_every == 0):
                save_checkpoint(run, st, step, elapsed0 + time.monotonic() - t_loop, False, extra)
            if stopped:
                break
        bar.close()
        finished = step >= opts.steps
        if finished:
            save_checkpoint(run, st, step, elapsed0 + time.monotonic() - t_loop, True, extra)
    return {"step": step, "finished": finished, "stopped": None if finished else stopped}


# --- command line -------------------------------------------------------------------------
def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("stage", choices=STAGES, help="vq first, then utt and dmd (both need the vq)")
    p.add_argument("--data", required=True, help="processed dataset folder (ude data build)")
    p.add_argument("--out", required=True, help="model bundle folder being built; training state in OUT/train")
    p.add_argument("--config", help="default, paper or a config JSON file (default: the bundle's, else default)")
    p.add_argument("--steps", type=int, default=20000, help="total optimiser steps of this stage (default 20000)")
    p.add_argument("--batch", type=int, default=32, help="windows per step and process (default 32)")
    p.add_argument("--lr", type=float, help="peak learning rate (default vq 2e-4, utt 2e-4, dmd 1e-4)")
    p.add_argument("--warmup", type=int, default=500, help="linear warm-up steps (default 500)")
    p.add_argument("--schedule", choices=("cosine", "step", "constant"), default="cosine")
    p.add_argument("--window", type=int, help="frames per window (default vq 64, else the config's 160)")
    p.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when available")
    p.add_argument("--threads", type=int, help="torch CPU threads per process")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-every", type=int, default=500, help="validation every N steps (0: never)")
    p.add_argument("--ckpt-every", type=int, default=500, help="checkpoint every N steps")
    p.add_argument("--log-every", type=int, default=10, help="a log.csv row every N steps")
    p.add_argument("--time-limit", type=float, metavar="MINUTES", help="stop cleanly with a checkpoint after this")
    p.add_argument("--fresh", action="store_true", help="ignore this stage's checkpoint and start over")
    p.add_argument("--card", help="model card (Markdown) to put in the bundle")
    p.add_argument("--no-adv", dest="adv", action="store_false", help="utt: no discriminator")
    p.add_argument("--adv-start", type=int, help="utt: step the adversarial loss starts (default steps/5)")
    p.add_argument("--audio-ratio", type=float, default=0.3, help="utt: share of steps on music (default 0.3)")
    p.add_argument("--audio-batch", type=int, help="utt: windows per music step (default: --batch)")
    p.add_argument("--balance", type=float, default=0.0, metavar="ALPHA",
                   help="draw clips with weight (clips of their kind) ** -ALPHA; 0 uniform (default), "
                        "1 every kind equally")
    p.add_argument("--token-stride", type=int, default=8, help="utt/dmd: tokens between cached windows")
    p.add_argument("--restart-every", type=int, default=200, help="vq: dead-code restart interval")
    p.add_argument("--decoder-only", action="store_true",
                   help="vq: train only the decoder (with --init): the tokens stay, so the utt and dmd stay valid")
    p.add_argument("--foot-weight", type=float, default=0.0,
                   help="vq, dmd: weight of the feet's contact and velocity losses (default 0: off)")
    p.add_argument("--speed-weight", type=float, default=0.0,
                   help="vq: weight of the joints' mean speed per frame against the real one (default 0: off)")
    p.add_argument("--beat-weight", type=float, default=0.0,
                   help="utt: weight of the music steps' beat loss, the body slowing on the beats (default 0: off)")
    p.add_argument("--self-retrieval", type=float, default=0.0, metavar="SHARE",
                   help="utt with retrieval: share of the retrieved text windows whose first slot holds "
                        "their own clip (default 0)")
    p.add_argument("--token-noise", type=float, default=0.0, metavar="RATE",
                   help="utt: each window's history tokens replaced by random codes at a rate drawn "
                        "from [0, RATE] (default 0: off)")
    p.add_argument("--music-token-noise", type=float, default=None, metavar="RATE",
                   help="utt: that rate on the music windows alone (default: --token-noise's)")
    p.add_argument("--dance-prompt", type=float, default=0.5, metavar="SHARE",
                   help="utt, a config with music prompts: share of the dance music windows that carry "
                        "their clip's text; the rest teach music alone (default 0.5)")
    p.add_argument("--hold-music", type=float, default=0.0, metavar="WEIGHT",
                   help="utt, with --init: music windows without a prompt also learn the --init bundle's "
                        "own next-token distribution (KL at this weight), so a fine-tune keeps what music "
                        "alone made (default 0: off)")
    p.add_argument("--beat-reward", type=float, default=0.0, metavar="WEIGHT",
                   help="utt: music windows are also drawn by the UTT itself and rewarded for beat alignment "
                        "(REINFORCE; with --hold-music those draws are also held near the --init bundle; "
                        "default 0: off)")
    p.add_argument("--beat-draws", action="store_true",
                   help="utt, with --beat-weight: the beat loss is taken on music windows the UTT draws itself, "
                        "as at generation, instead of on teacher-forced ones")
    p.add_argument("--grad-clip", type=float, default=1.0)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--text-weights", help="CLIP ViT-B/32 weights, for a config with the CLIP text encoder")
    p.add_argument("--init", metavar="BUNDLE",
                   help="fine-tune: a fresh stage starts from this bundle's weights of its modules")
    p.add_argument("--quiet", dest="progress", action="store_false", help="no progress bar or messages")


def options_from_args(a) -> TrainOptions:
    names = {f.name for f in dataclasses.fields(TrainOptions)}
    return TrainOptions(**{k: v for k, v in vars(a).items() if k in names})


def cmd_train(a) -> int:
    result = train(options_from_args(a))
    return 0 if result["finished"] else EXIT_STOPPED


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Register `ude train` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "train", help="train a stage (vq, utt, dmd) of a model bundle",
        description="Train one stage; resumes from OUT/train/STAGE, logs to OUT/train/STAGE/log.csv. "
                    f"Exit status {EXIT_STOPPED} when stopped early (time limit, Ctrl-C) with a checkpoint. "
                    "Several processes: torchrun --nproc_per_node N -m ude_research.train.train STAGE ...")
    _add_arguments(p)
    p.set_defaults(func=cmd_train)
    return p


def main(argv: list[str] | None = None) -> int:
    """`python -m ude_research.train.train STAGE ...`, the entry point for torchrun."""
    p = argparse.ArgumentParser(prog="ude train", description="Train one stage of a UDE model bundle.")
    _add_arguments(p)
    a = p.parse_args(argv)
    try:
        return cmd_train(a)
    except UDEError as e:
        print(f"ude: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ude: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
