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

Heavy imports (torch, safetensors, tqdm) live inside functions so that importing this
module to register the CLI subcommand stays cheap.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .dataset import draw_clips, stratum_weights
from .errors import UDEError, atomic_output

STAGES = ("vq", "utt", "dmd")
STAGE_MODULES = {"vq": ("vq",), "utt": ("mate", "utt", "discriminator"), "dmd": ("dmd",)}
STAGE_LR = {"vq": 2e-4, "utt": 2e-4, "dmd": 1e-4}
VQ_WINDOW = 64
EXIT_STOPPED = 75  # EX_TEMPFAIL: stopped early with a checkpoint; run again to resume
COLUMNS = {
    "vq": ["loss", "rec", "vel", "codebook", "commit", "usage", "perplexity", "restarted",
           "val_loss", "val_rec", "val_usage"],
    "utt": ["loss", "ce_text", "acc_text", "ce_audio", "acc_audio", "adv_g", "adv_d",
            "val_ce_text", "val_acc_text", "val_ce_audio", "val_acc_audio"],
    "dmd": ["loss", "val_loss"],
}


@dataclass
class TrainOptions:
    stage: str
    data: str
    out: str
    config: object = None       # preset name, config JSON file or UDEConfig; None: the bundle's, else "default"
    steps: int = 20000
    batch: int = 32             # windows per process
    lr: float | None = None     # None: STAGE_LR
    warmup: int = 500
    schedule: str = "cosine"    # cosine (to 10 %), step (x0.1 at 2/3), constant
    window: int | None = None   # frames; None: 64 for vq, config.window_frames otherwise
    device: str | None = None   # None: cuda when available
    threads: int | None = None
    seed: int = 0
    val_every: int = 500
    ckpt_every: int = 500
    log_every: int = 10
    time_limit: float | None = None  # minutes of wall time for this run
    fresh: bool = False
    card: str | None = None
    adv: bool = True
    adv_start: int | None = None     # None: a fifth of --steps
    audio_ratio: float = 0.3         # share of utt steps on music batches
    audio_batch: int | None = None   # windows per music batch (None: batch); a music window costs ~20 text ones
    token_stride: int = 8            # tokens between cached window starts
    restart_every: int = 200
    grad_clip: float = 1.0
    weight_decay: float = 0.01
    text_weights: str | None = None  # CLIP weights for a config trained with CLIP
    progress: bool = True
    text_encoder: object = None      # a loaded TextEncoder to reuse (Python callers, tests)
    stop_after: int | None = None    # stop cleanly after this many steps of this run, like time_limit
    init: str | None = None          # fine-tuning: a fresh stage starts from this bundle's weights
    balance: float = 0.0             # clips drawn with weight (clips in their stratum) ** -balance


# The options that shape what a run learns; state.json keeps them so that a bundle can say how
# it was made and a resume with other ones is pointed out (device, paths, logging are left out).
RECIPE = ("steps", "batch", "lr", "warmup", "schedule", "window", "seed", "adv", "adv_start",
          "audio_ratio", "audio_batch", "token_stride", "restart_every", "grad_clip",
          "weight_decay", "init", "balance")


def recipe(opts: TrainOptions) -> dict:
    return {k: getattr(opts, k) for k in RECIPE}


# --- small helpers ------------------------------------------------------------------------
def lr_at(step: int, base: float, warmup: int, total: int, schedule: str) -> float:
    if warmup > 0 and step < warmup:
        return base * (step + 1) / warmup
    if schedule == "constant":
        return base
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    if schedule == "cosine":
        return base * (0.1 + 0.45 * (1 + math.cos(math.pi * p)))
    return base * (0.1 if p >= 2 / 3 else 1.0)


def _digest(h, path: Path) -> None:
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)


def dataset_key(root: Path, stats: dict) -> str:
    """Changes whenever the dataset's clips or the statistics its frames are normalised
    with (`stats`, those in use) change."""
    h = hashlib.sha256()
    _digest(h, root / "clips.json")
    for k in sorted(stats):
        h.update(k.encode() + np.ascontiguousarray(stats[k], np.float32).tobytes())
    for name in ("motion.npy", "audio.npy"):
        h.update(f"{name}:{(root / name).stat().st_size if (root / name).exists() else -1};".encode())
    return h.hexdigest()[:16]


def _use_bundle_stats(ds, out: Path) -> None:
    """The utt and dmd stages normalise with the bundle's statistics (a VQ fine-tuned with
    --init, with the init bundle's), those its VQ was trained with, even when the dataset
    was rebuilt since (a rebuild with more music shifts them): otherwise the VQ would
    tokenise frames it never saw, and the bundle's statistics would be replaced under its
    other modules at export."""
    from .bundle import _read_safetensors

    file = out / "stats.safetensors"
    if not file.is_file():
        return
    own = {k: v.numpy() for k, v in _read_safetensors(file).items() if k in ds.stats}
    for k, v in own.items():
        if v.shape != ds.stats[k].shape:
            raise UDEError(f"{file}: {k} has {v.shape[0]} values but dataset {ds.root} has {ds.stats[k].shape[0]}")
    ds.stats = {**ds.stats, **own}


def weights_key(path: Path) -> str:
    """Hash of a safetensors file's tensors (names, shapes, bytes), not of its layout on disk."""
    import torch
    from safetensors.torch import load_file

    h = hashlib.sha256()
    tensors = load_file(str(path))
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


class _Meter:
    """Averages of the metrics seen since the last `take()`, per key."""

    def __init__(self):
        self.sums, self.counts = {}, {}

    def add(self, metrics: dict) -> None:
        # values may be tensors: summed where they are, read back only by take(), so a GPU
        # is not made to wait every step
        for k, v in metrics.items():
            v = v.detach() if hasattr(v, "detach") else v
            self.sums[k] = self.sums[k] + v if k in self.sums else v
            self.counts[k] = self.counts.get(k, 0) + 1

    def take(self) -> dict:
        out = {k: float(self.sums[k]) / self.counts[k] for k in self.sums}
        self.sums, self.counts = {}, {}
        return out


class _Stopper:
    """Ctrl-C / SIGTERM set a flag the loop checks after each step; a second Ctrl-C aborts."""

    def __init__(self):
        self.reason, self._old = None, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.reason is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.reason = "interrupted" if signum == signal.SIGINT else "terminated"

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


class _Dist:
    """World size, rank and device; the few collectives the loop needs (no-ops alone)."""

    def __init__(self, device: str | None):
        import torch

        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local = int(os.environ.get("LOCAL_RANK", "0"))
        if device not in (None, "cpu", "cuda"):
            raise UDEError(f"--device must be cpu or cuda, got {device!r}")
        if device == "cuda" and not torch.cuda.is_available():
            raise UDEError("--device cuda: no CUDA GPU is available to torch")
        cuda = device == "cuda" or (device is None and torch.cuda.is_available())
        self.device = torch.device("cuda", self.local if self.world > 1 else torch.cuda.current_device()) \
            if cuda else torch.device("cpu")
        if cuda:
            torch.cuda.set_device(self.device)
            torch.set_float32_matmul_precision("high")
        if self.world > 1:
            import atexit
            import datetime

            import torch.distributed as dist

            if not dist.is_initialized():
                # generous timeout: rank 0 alone tokenises the dataset while the others wait
                dist.init_process_group("nccl" if cuda else "gloo", timeout=datetime.timedelta(hours=2))
                # kept for later train() calls of this process (setting a group up again under
                # torchrun can hang); taken down when the process ends
                atexit.register(dist.destroy_process_group)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self):
        if self.world > 1:
            import torch.distributed as dist
            if self.device.type == "cuda":
                dist.barrier(device_ids=[self.device.index])
            else:
                dist.barrier()

    def any(self, flag: bool) -> bool:
        if self.world == 1:
            return flag
        import torch
        import torch.distributed as dist
        t = torch.tensor([float(flag)], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def gather(self, obj) -> list:
        if self.world == 1:
            return [obj]
        import torch.distributed as dist
        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def sum_(self, tensor):
        if self.world > 1:
            import torch.distributed as dist
            dist.all_reduce(tensor)
        return tensor

    def wrap(self, module, find_unused: bool = False):
        if self.world == 1:
            return module
        from torch.nn.parallel import DistributedDataParallel as DDP
        ids = [self.device.index] if self.device.type == "cuda" else None
        # buffers stay per process: the VQ's usage counters and restart pool are per-rank data
        return DDP(module, device_ids=ids, broadcast_buffers=False, find_unused_parameters=find_unused)



def _say(run, msg: str) -> None:
    if run.dist.main and run.opts.progress:
        print(f"ude train {run.opts.stage}: {msg}", file=sys.stderr, flush=True)


def _optimizer(module, lr: float, weight_decay: float, betas=(0.9, 0.99)):
    """AdamW with decay on weight matrices only, not on codebooks, embeddings, positions, norms."""
    import torch

    decay, rest = [], []
    for name, p in module.named_parameters():
        if not p.requires_grad:
            continue
        leaf = name.rsplit(".", 1)[-1]
        plain = p.dim() >= 2 and "codebook" not in name and "emb" not in name and "pos" not in leaf \
            and "token" not in leaf
        (decay if plain else rest).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": rest, "weight_decay": 0.0}], lr=lr, betas=betas)


def _step(loss, module, optimizer, clip: float) -> None:
    import torch

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip > 0:
        torch.nn.utils.clip_grad_norm_(module.parameters(), clip)
    optimizer.step()


# --- the run: data, config, bundle --------------------------------------------------------
@dataclass
class _Run:
    opts: TrainOptions
    dist: _Dist
    ds: object           # MotionDataset
    cfg: object          # UDEConfig
    out: Path
    dir: Path            # out/train/<stage>
    window: int
    lr: float
    rng: np.random.Generator
    data_key: str


def _resolve_config(opts: TrainOptions, ds, out: Path):
    from .bundle import load_bundle
    from .config import UDEConfig, config_by_name
    from .features import FRAME_DIMS

    want_dim = FRAME_DIMS[ds.frame_repr]
    existing = load_bundle(out, only=()).config if (out / "config.json").is_file() else None
    given = opts.config
    if given is None:
        cfg = existing if existing is not None else config_by_name("default")
        preset = existing is None
    elif isinstance(given, UDEConfig):
        cfg, preset = given, False
    elif Path(str(given)).suffix == ".json" or Path(str(given)).is_file():
        try:
            doc = json.loads(Path(given).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise UDEError(f"config file {given}: unreadable ({e})") from e
        cfg, preset = UDEConfig.from_dict(doc.get("config", doc) if isinstance(doc, dict) else doc), False
    else:
        cfg, preset = config_by_name(str(given)), True
    if cfg.frame_dim != want_dim:
        if not preset:
            raise UDEError(f"config has frame_dim {cfg.frame_dim} but dataset {ds.root} has {ds.frame_repr} "
                           f"frames ({want_dim})")
        cfg = dataclasses.replace(cfg, frame_dim=want_dim)  # presets follow the dataset's layout
    if existing is not None and existing.to_dict() != cfg.to_dict():
        raise UDEError(f"{out} holds a bundle with config '{existing.name}' that differs from the one asked "
                       "for; train into a new --out folder")
    return cfg


def _card(run) -> str:
    saved = run.out / "train" / "MODEL_CARD.md"
    if run.opts.card:
        path = Path(run.opts.card)
        if not path.is_file():
            raise UDEError(f"--card {path}: file not found")
        text = path.read_text(encoding="utf-8")
        if run.dist.main:
            with atomic_output(saved) as tmp:
                tmp.write_text(text, encoding="utf-8")
        return text
    if saved.is_file():
        return saved.read_text(encoding="utf-8")
    clips = run.ds.clips
    sources = sorted({c.source for c in clips})
    hours = sum(c.length for c in clips) / run.cfg.fps / 3600
    return (f"# UDE model card (placeholder)\n\nConfig `{run.cfg.name}`, trained with `ude train` on the "
            f"dataset {run.ds.root.name} ({len(clips)} clips, {hours:.2f} h; sources: {', '.join(sources)}).\n"
            "Replace this file with the card of the data build, which names each source and its licence.\n")


def _export(run, modules: dict, card: str) -> None:
    """Write this stage's `modules` into the bundle at --out; the other modules stay as they are.

    save_bundle replaces its whole folder, which would take train/ with it, so the stage's
    files are built as a bundle beside the training state and moved in one by one (each
    move atomic; config.json, identical for every stage, last)."""
    from .bundle import default_stats, save_bundle

    stats = default_stats(run.cfg)
    stats.update({k: np.asarray(v, np.float32) for k, v in run.ds.stats.items()})
    staging = run.out / "train" / ".export"
    shutil.rmtree(staging, ignore_errors=True)
    save_bundle(staging, run.cfg, modules, stats, card)
    for name in [f"{m}.safetensors" for m in modules] + ["stats.safetensors", "MODEL_CARD.md", "config.json"]:
        os.replace(staging / name, run.out / name)
    shutil.rmtree(staging, ignore_errors=True)


# --- tokens of every window, cached -------------------------------------------------------
@dataclass
class _Tokens:
    table: np.ndarray   # (M, 4): clip index, first frame, offset into tokens, token count
    tokens: np.ndarray  # flat token ids
    by_clip: dict       # clip index -> row indices of its windows

    def rows(self, clip_index: int) -> np.ndarray:
        return self.by_clip.get(clip_index, np.zeros(0, np.int64))


def _windows(ds, window: int, stride_frames: int) -> list[tuple[int, int, int]]:
    """(clip index, first frame, frames) of every cached window of the train and val clips."""
    out = []
    for ci, clip in enumerate(ds.clips):
        n = clip.length // 4 * 4
        if clip.split not in ("train", "val") or n < 4:
            continue
        if n <= window:
            out.append((ci, 0, n))
            continue
        starts = list(range(0, n - window + 1, stride_frames))
        if starts[-1] != n - window:
            starts.append(n - window)  # the clip's end, so no frame is left out
        out += [(ci, s, window) for s in starts]
    return out


def _frames(ds, clip, start: int, n: int) -> np.ndarray:
    from .dataset import face_forward

    raw = np.asarray(ds.motion[clip.start + start:clip.start + start + n])
    return ds.normalise_motion(face_forward(raw, ds.frame_repr)).astype(np.float32)


def _load_tokens(run, vq_key: str) -> _Tokens:
    """Tokenise every window with the bundle's VQ once; reuse the cache while dataset and VQ stay."""
    import torch

    from .bundle import load_bundle

    path = run.out / "train" / "tokens.npz"
    stride = max(1, run.opts.token_stride)
    key = f"{run.data_key}:{vq_key}:{run.cfg.window_frames}:{stride}"
    fresh = not path.is_file()
    if not fresh:
        with np.load(path, allow_pickle=False) as z:
            fresh = str(z["key"]) != key
    if fresh and run.dist.main:
        _say(run, "tokenising the dataset with the trained VQ")
        vq = load_bundle(run.out, only=("vq",), device=run.dist.device).vq.eval()
        wins = _windows(run.ds, run.cfg.window_frames, stride * run.cfg.downsample)
        table = np.zeros((len(wins), 4), np.int64)
        chunks = []
        offset = 0
        by_len = {}
        for i, w in enumerate(wins):
            by_len.setdefault(w[2], []).append(i)
        codes = [None] * len(wins)
        parts = [(n, rows[j:j + 64]) for n, rows in by_len.items() for j in range(0, len(rows), 64)]
        from tqdm import tqdm

        with torch.inference_mode():
            for n, part in tqdm(parts, desc="tokenise", unit="batch", file=sys.stderr, leave=False,
                                disable=not run.opts.progress):
                x = np.stack([_frames(run.ds, run.ds.clips[wins[r][0]], wins[r][1], n) for r in part])
                idx = vq.encode(torch.from_numpy(x).to(run.dist.device)).cpu().numpy()
                for r, t in zip(part, idx):
                    codes[r] = t
        for i, (ci, s, n) in enumerate(wins):
            table[i] = (ci, s, offset, len(codes[i]))
            chunks.append(codes[i])
            offset += len(codes[i])
        flat = np.concatenate(chunks).astype(np.int32) if chunks else np.zeros(0, np.int32)
        with atomic_output(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, key=np.array(key), table=table, tokens=flat)
    run.dist.barrier()
    with np.load(path, allow_pickle=False) as z:
        table, flat = z["table"], z["tokens"]
    by_clip = {}
    for r, ci in enumerate(table[:, 0]):
        by_clip.setdefault(int(ci), []).append(r)
    return _Tokens(table, flat, {k: np.asarray(v) for k, v in by_clip.items()})


def _pick_rows(tok: _Tokens, clips: list[int], batch: int, rng, p: np.ndarray | None = None) -> list[int]:
    """Clips uniformly (as MotionDataset.sample) or with probabilities p, then one of each
    clip's windows."""
    picks = [clips[i] for i in draw_clips(len(clips), batch, rng, p)]
    return [int(tok.rows(c)[rng.integers(0, len(tok.rows(c)))]) for c in picks]


def _token_batch(run, tok: _Tokens, rows: list[int]):
    """Tokens (B, N) edge-padded, token mask (B, N), per row (clip, first frame, tokens)."""
    import torch

    max_tokens = run.window // run.cfg.downsample
    spans = [(int(tok.table[r, 0]), int(tok.table[r, 1]), min(int(tok.table[r, 3]), max_tokens)) for r in rows]
    n = max(s[2] for s in spans)
    ids = np.zeros((len(rows), n), np.int64)
    mask = np.zeros((len(rows), n), bool)
    for i, (r, (_, _, k)) in enumerate(zip(rows, spans)):
        t = tok.tokens[tok.table[r, 2]:tok.table[r, 2] + k]
        ids[i, :k], ids[i, k:], mask[i, :k] = t, t[-1], True
    dev = run.dist.device
    return torch.from_numpy(ids).to(dev), torch.from_numpy(mask).to(dev), spans


# --- stage: VQ ----------------------------------------------------------------------------
class _VQStage:
    def __init__(self, run):
        import torch

        from .bundle import build_module

        self.run = run
        cfg, ds = run.cfg, run.ds
        if run.window % cfg.downsample or run.window < cfg.downsample:
            raise UDEError(f"--window {run.window} must be a positive multiple of {cfg.downsample} frames")
        self.clips = [c for c in ds.split("train") if c.length >= run.window]
        if not self.clips:
            raise UDEError(f"no training clip in {ds.root} is as long as the {run.window}-frame window; "
                           "use a smaller --window")
        self.val_clips = [c for c in ds.split("val") if c.length >= run.window]
        self.p = stratum_weights(self.clips, run.opts.balance)
        torch.manual_seed(run.opts.seed)
        self.vq = build_module("vq", cfg).to(run.dist.device).train()
        self.model = run.dist.wrap(self.vq)
        self.modules = {"vq": self.vq}
        self.optimizers = {"vq": _optimizer(self.vq, run.lr, run.opts.weight_decay)}
        self.counts = torch.zeros(cfg.codebook_size, device=run.dist.device)
        self.restarted = 0

    def buffers(self) -> dict:
        """Quantizer training state (usage since the last restart, restart pool), kept in the
        checkpoint so a resumed run restarts the same codes an uninterrupted one would."""
        q = self.vq.quantizer
        return {"usage": q.usage, "pool": q.pool, "pool_filled": q.pool_filled}

    def set_buffers(self, tensors: dict) -> None:
        q = self.vq.quantizer
        q.usage.copy_(tensors["usage"] if self.run.dist.main else 0 * tensors["usage"])
        q.pool = tensors["pool"].clone()
        q.pool_filled.copy_(tensors["pool_filled"])

    def train_step(self, step: int, fresh_start: bool) -> dict:
        import torch

        run = self.run
        b = run.ds.sample(self.clips, run.opts.batch, run.window, run.rng, self.p)
        x = torch.from_numpy(b.motion).to(run.dist.device)
        _, losses, idx = self.model(x)
        _step(losses["loss"], self.vq, self.optimizers["vq"], run.opts.grad_clip)
        self.counts += torch.bincount(idx.flatten(), minlength=self.counts.numel())
        every = run.opts.restart_every
        if (fresh_start and step == 0) or (every > 0 and (step + 1) % every == 0):
            self.restarted += self._restart(step)
        return {k: v for k, v in losses.items() if k in COLUMNS["vq"]}

    def _restart(self, step: int) -> int:
        """Restart codes dead on every process: usage summed, rank 0 picks, codebook broadcast."""
        import torch

        d, q = self.run.dist, self.vq.quantizer
        d.sum_(q.usage)
        n = 0
        if d.main:
            gen = torch.Generator(device=d.device).manual_seed(self.run.opts.seed * 100003 + step)
            n = q.restart_dead_codes(generator=gen)
        else:
            q.usage.zero_()
        if d.world > 1:
            import torch.distributed as dist
            dist.broadcast(q.codebook.data, 0)
        return n

    def log_extra(self) -> dict:
        """Codebook usage over the steps since the last row (all processes)."""
        from .vq import codebook_usage

        counts = self.run.dist.sum_(self.counts.clone())
        self.counts.zero_()
        u = codebook_usage(_expand(counts.round().long().cpu()), self.run.cfg.codebook_size)
        out = {"usage": u["usage"], "perplexity": u["perplexity"], "restarted": self.restarted}
        self.restarted = 0
        return out

    def validate(self) -> dict:
        import torch

        from .vq import codebook_usage

        run = self.run
        if not self.val_clips:
            return {}
        self.vq.eval()
        rec, loss, idx_all = [], [], []
        with torch.no_grad():
            for i in range(4):
                b = run.ds.sample(self.val_clips, run.opts.batch, run.window, np.random.default_rng(1000 + i))
                _, losses, idx = self.vq(torch.from_numpy(b.motion).to(run.dist.device))
                rec.append(float(losses["rec"]))
                loss.append(float(losses["loss"]))
                idx_all.append(idx.flatten().cpu())
        self.vq.train()
        usage = codebook_usage(torch.cat(idx_all), run.cfg.codebook_size)["usage"]
        return {"val_loss": float(np.mean(loss)), "val_rec": float(np.mean(rec)), "val_usage": usage}

    def export(self) -> dict:
        return {"vq": self.vq}


def _expand(counts):
    """A histogram back to indices, as codebook_usage takes indices."""
    import torch
    return torch.repeat_interleave(torch.arange(len(counts)), counts)


# --- stage: MATE + UTT (+ discriminator) --------------------------------------------------
class _TextCache:
    """Frozen text encoder outputs per distinct string (fp16 on the CPU)."""

    def __init__(self, encoder):
        self.encoder, self.store = encoder, {}

    def batch(self, texts: list[str], device):
        import torch

        missing = sorted({t for t in texts if t not in self.store})
        for i in range(0, len(missing), 64):
            part = missing[i:i + 64]
            hidden, mask = self.encoder.encode(part)
            for j, t in enumerate(part):
                self.store[t] = hidden[j, : int(mask[j].sum())].half().cpu()
        length = max(len(self.store[t]) for t in texts)
        feats = torch.zeros(len(texts), length, self.encoder.dim)
        mask = torch.zeros(len(texts), length, dtype=torch.bool)
        for i, t in enumerate(texts):
            h = self.store[t]
            feats[i, : len(h)], mask[i, : len(h)] = h.float(), True
        return feats.to(device), mask.to(device)


def _generator_module(mate, utt, per_token: int):
    """MATE + UTT as one module, so DistributedDataParallel sees one forward per step."""
    import torch.nn as nn

    from .utt import audio_slots

    class Generator(nn.Module):
        def __init__(self):
            super().__init__()
            self.mate, self.utt = mate, utt

        def forward(self, features, mask, modality, tokens):
            glob, seq, seq_mask = self.mate(features, mask, modality)
            slots = audio_slots(seq, per_token) if modality == "audio" else None
            return glob, self.utt(glob, seq, seq_mask, tokens, slots=slots)

    return Generator()


class _TokenData:
    """The cached token windows of the train and val clips, grouped for sampling."""

    def __init__(self, run, vq_key: str):
        cfg, ds = run.cfg, run.ds
        if run.window % cfg.downsample or not cfg.downsample <= run.window <= cfg.window_frames:
            raise UDEError(f"--window for {run.opts.stage} must be a multiple of {cfg.downsample} frames "
                           f"up to {cfg.window_frames}, got {run.window}")
        self.tok = _load_tokens(run, vq_key)
        self.clips = {s: [i for i, c in enumerate(ds.clips) if c.split == s and len(self.tok.rows(i))]
                      for s in ("train", "val")}
        has_text = lambda c: any(t.strip() for t in c.texts)  # noqa: E731
        has_audio = lambda c: ds.audio is not None and c.has_audio  # noqa: E731
        self.pools = {(s, m): [i for i in self.clips[s] if (has_text if m == "text" else has_audio)(ds.clips[i])]
                      for s in ("train", "val") for m in ("text", "audio")}


class _UTTStage:
    def __init__(self, run, vq_key: str):
        import torch

        from .bundle import build_module, load_bundle

        self.run, cfg, ds = run, run.cfg, run.ds
        data = _TokenData(run, vq_key)
        self.tok, self.pools = data.tok, data.pools
        ratio = min(max(run.opts.audio_ratio, 0.0), 1.0)
        for s in ("train", "val"):  # --audio-ratio 0 or 1 trains (and validates) one modality only
            if ratio == 0.0:
                self.pools[s, "audio"] = []
            if ratio == 1.0:
                self.pools[s, "text"] = []
        if not self.pools["train", "text"] and not self.pools["train", "audio"]:
            raise UDEError(f"dataset {ds.root} has no training clip with "
                           + ("music" if ratio == 1.0 else "text" if ratio == 0.0 else "text or music"))
        self.p = {k: stratum_weights([ds.clips[i] for i in v], run.opts.balance) for k, v in self.pools.items()}
        self.audio_ratio = 0.0 if not self.pools["train", "audio"] else 1.0 if not self.pools["train", "text"] \
            else ratio
        self.texts = None
        if self.pools["train", "text"] or self.pools["val", "text"]:
            from .text import load_text_encoder

            enc = run.opts.text_encoder or load_text_encoder(cfg.text_encoder, run.opts.text_weights)
            if enc.id != cfg.text_encoder or enc.dim != cfg.text_dim:
                raise UDEError(f"config wants text encoder {cfg.text_encoder} ({cfg.text_dim}), "
                               f"got {enc.id} ({enc.dim})")
            self.texts = _TextCache(enc.to(run.dist.device))
        dev = run.dist.device
        self.vq = load_bundle(run.out, only=("vq",), device=dev).vq.eval().requires_grad_(False)
        torch.manual_seed(run.opts.seed)
        self.mate = build_module("mate", cfg).to(dev).train()
        self.utt = build_module("utt", cfg).to(dev).train()
        self.disc = build_module("discriminator", cfg).to(dev).train()
        self.gen_core = _generator_module(self.mate, self.utt, cfg.audio_per_token)
        # one modality per step: the other modality's input projection gets no gradient
        self.gen = run.dist.wrap(self.gen_core, find_unused=True)
        self.disc_ddp = run.dist.wrap(self.disc)
        self.modules = {"mate": self.mate, "utt": self.utt, "discriminator": self.disc}
        self.optimizers = {"gen": _optimizer(self.gen_core, run.lr, run.opts.weight_decay),
                           "disc": _optimizer(self.disc, run.lr, run.opts.weight_decay, betas=(0.5, 0.9))}
        self.adv = run.opts.adv and cfg.utt.adv_weight > 0
        self.adv_start = run.opts.adv_start if run.opts.adv_start is not None else run.opts.steps // 5
        self.used_adv = False

    def condition(self, modality: str, rows: list[int], spans, rng):
        """MATE input for the windows: one text per clip, or the music under the window."""
        import torch

        ds, dev = self.run.ds, self.run.dist.device
        if modality == "text":
            texts = []
            for ci, _, _ in spans:
                options = [t for t in ds.clips[ci].texts if t.strip()]
                texts.append(options[int(rng.integers(0, len(options)))] if rng is not None else options[0])
            return self.texts.batch(texts, dev)
        per = self.run.cfg.audio_per_token
        n = max(s[2] for s in spans) * per
        audio = np.zeros((len(rows), n, ds.audio.shape[1]), np.float32)
        mask = np.zeros((len(rows), n), bool)
        for i, (ci, start, k) in enumerate(spans):
            clip = ds.clips[ci]
            a = clip.audio_start + start * per // self.run.cfg.downsample
            chunk = np.asarray(ds.audio[a:a + k * per])
            audio[i, :len(chunk)], mask[i, :len(chunk)] = ds.normalise_audio(chunk), True
        return torch.from_numpy(audio).to(dev), torch.from_numpy(mask).to(dev)

    def train_step(self, step: int, fresh_start: bool) -> dict:
        import torch
        import torch.nn.functional as F

        from .discriminator import discriminator_loss, generator_loss

        run = self.run
        # the same modality on every process (a step-seeded draw), its own windows per process
        modality = "audio" if np.random.default_rng((run.opts.seed, step)).random() < self.audio_ratio else "text"
        size = (run.opts.audio_batch or run.opts.batch) if modality == "audio" else run.opts.batch
        rows = _pick_rows(self.tok, self.pools["train", modality], size, run.rng, self.p["train", modality])
        tokens, tmask, spans = _token_batch(run, self.tok, rows)
        feats, fmask = self.condition(modality, rows, spans, run.rng)
        glob, logits = self.gen(feats, fmask, modality, tokens)
        ce = F.cross_entropy(logits[tmask], tokens[tmask])
        acc = (logits.argmax(-1) == tokens)[tmask].float().mean()
        out = {f"ce_{modality}": ce, f"acc_{modality}": acc}
        loss = ce
        adv = self.adv and step >= self.adv_start
        if adv:
            self.used_adv = True
            # straight-through Gumbel-softmax: the decoder sees real codes, gradients the soft mix;
            # padding gets the real tokens on both sides so it tells the discriminator nothing
            probs = F.gumbel_softmax(logits, tau=1.0, hard=True)
            probs = torch.where(tmask[..., None], probs, F.one_hot(tokens, probs.shape[-1]).to(probs))
            fake = self.vq.decode_soft(probs)
            self.disc.requires_grad_(False)
            g_adv = generator_loss(self.disc(fake, glob.detach())[tmask])
            self.disc.requires_grad_(True)
            loss = loss + run.cfg.utt.adv_weight * g_adv
            out["adv_g"] = g_adv
        _step(loss, self.gen_core, self.optimizers["gen"], run.opts.grad_clip)
        if adv:
            with torch.no_grad():
                # real side through the same decoder: the discriminator judges token sequences,
                # not the VQ's reconstruction error, which the UTT cannot change
                real = self.vq.decode(tokens)
            g = glob.detach()
            scores = self.disc_ddp(torch.cat([real, fake.detach()]), torch.cat([g, g]))
            r, f = scores.chunk(2)
            d_loss = discriminator_loss(r[tmask], f[tmask])
            _step(d_loss, self.disc, self.optimizers["disc"], run.opts.grad_clip)
            out["adv_d"] = d_loss
        out["loss"] = loss
        return out

    def log_extra(self) -> dict:
        return {}

    def validate(self) -> dict:
        import torch
        import torch.nn.functional as F

        run, out = self.run, {}
        self.gen_core.eval()
        with torch.no_grad():
            for modality in ("text", "audio"):
                clips = self.pools["val", modality][:64]
                if not clips:
                    continue
                rows = [int(self.tok.rows(c)[0]) for c in clips]
                ce, acc, count = 0.0, 0.0, 0
                for i in range(0, len(rows), run.opts.batch):
                    tokens, tmask, spans = _token_batch(run, self.tok, rows[i:i + run.opts.batch])
                    feats, fmask = self.condition(modality, rows[i:i + run.opts.batch], spans, None)
                    _, logits = self.gen_core(feats, fmask, modality, tokens)
                    k = int(tmask.sum())
                    ce += float(F.cross_entropy(logits[tmask], tokens[tmask], reduction="sum"))
                    acc += float((logits.argmax(-1) == tokens)[tmask].sum())
                    count += k
                out[f"val_ce_{modality}"], out[f"val_acc_{modality}"] = ce / count, acc / count
        self.gen_core.train()
        return out

    def export(self) -> dict:
        mods = {"mate": self.mate, "utt": self.utt}
        if self.used_adv:
            mods["discriminator"] = self.disc
        return mods


# --- stage: DMD ---------------------------------------------------------------------------
class _DMDStage:
    def __init__(self, run, vq_key: str):
        import torch

        from .bundle import build_module
        from .diffusion import GaussianDiffusion

        self.run = run
        data = _TokenData(run, vq_key)
        self.tok, self.train_clips, self.val_clips = data.tok, data.clips["train"], data.clips["val"]
        self.train_p = stratum_weights([run.ds.clips[i] for i in self.train_clips], run.opts.balance)
        if not self.train_clips:
            raise UDEError(f"dataset {run.ds.root} has no training clip of at least one token")
        self.diffusion = GaussianDiffusion.from_config(run.cfg.dmd)
        torch.manual_seed(run.opts.seed)
        self.dmd = build_module("dmd", run.cfg).to(run.dist.device).train()
        _embed_codebook(self.dmd, run.out / "vq.safetensors")
        self.model = run.dist.wrap(self.dmd)
        self.modules = {"dmd": self.dmd}
        self.optimizers = {"dmd": _optimizer(self.dmd, run.lr, run.opts.weight_decay)}

    def log_extra(self) -> dict:
        return {}

    def batch(self, rows):
        import torch

        run = self.run
        tokens, _, spans = _token_batch(run, self.tok, rows)
        d = run.cfg.downsample
        x = np.zeros((len(rows), tokens.shape[1] * d, run.cfg.frame_dim), np.float32)
        mask = np.zeros(x.shape[:2], bool)
        for i, (ci, start, k) in enumerate(spans):
            x[i, :k * d], mask[i, :k * d] = _frames(run.ds, run.ds.clips[ci], start, k * d), True
        dev = run.dist.device
        return tokens, torch.from_numpy(x).to(dev), torch.from_numpy(mask).to(dev)

    def train_step(self, step: int, fresh_start: bool) -> dict:
        run = self.run
        tokens, x0, mask = self.batch(_pick_rows(self.tok, self.train_clips, run.opts.batch, run.rng, self.train_p))
        loss = self.diffusion.training_loss(lambda x_t, t: self.model(x_t, t, tokens), x0, mask,
                                            vel_weight=run.cfg.dmd.vel_weight, weights=self.dmd.channel_weights)
        _step(loss, self.dmd, self.optimizers["dmd"], run.opts.grad_clip)
        return {"loss": loss}

    def validate(self) -> dict:
        import torch

        run = self.run
        if not self.val_clips:
            return {}
        rows = [int(self.tok.rows(c)[0]) for c in self.val_clips[:64]]
        gen = torch.Generator(device=run.dist.device).manual_seed(0)
        self.dmd.eval()
        total, count = 0.0, 0
        with torch.no_grad():
            for i in range(0, len(rows), run.opts.batch):
                tokens, x0, mask = self.batch(rows[i:i + run.opts.batch])
                loss = self.diffusion.training_loss(lambda x_t, t: self.dmd(x_t, t, tokens), x0, mask,
                                                    generator=gen, vel_weight=run.cfg.dmd.vel_weight,
                                                    weights=self.dmd.channel_weights)
                total, count = total + float(loss) * len(tokens), count + len(tokens)
        self.dmd.train()
        return {"val_loss": total / count}

    def export(self) -> dict:
        return {"dmd": self.dmd}


def _embed_codebook(dmd, vq_file: Path) -> None:
    """Start the DMD's token embedding at the VQ's code vectors when the widths match: the
    tokens' meaning is then there from step one (a resumed run loads its own weights after)."""
    import torch

    from .bundle import _read_safetensors

    codes = _read_safetensors(vq_file).get("quantizer.codebook")
    if codes is not None and codes.shape == dmd.tok_emb.weight.shape:
        with torch.no_grad():
            dmd.tok_emb.weight.copy_(codes)


# --- checkpoints and the log --------------------------------------------------------------
def _rng_state(run) -> dict:
    import torch

    state = {"numpy": run.rng.bit_generator.state, "torch": torch.get_rng_state()}
    if run.dist.device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(run.dist.device)
    return state


def _save_checkpoint(run, st, step: int, elapsed: float, finished: bool, extra: dict) -> None:
    import torch
    from safetensors.torch import save_file

    states = run.dist.gather(_rng_state(run))  # collective: every process takes part
    if run.dist.main:
        model_name, optim_name = f"model-{step:08d}.safetensors", f"optim-{step:08d}.pt"
        tensors = {f"{name}.{k}": v.detach().cpu().contiguous() for name, m in st.modules.items()
                   for k, v in m.state_dict().items()}
        if hasattr(st, "buffers"):
            tensors.update({f"@{k}": v.detach().cpu().contiguous() for k, v in st.buffers().items()})
        with atomic_output(run.dir / model_name) as tmp:
            save_file(tensors, str(tmp), metadata={"stage": run.opts.stage, "step": str(step)})
        optim = {"optimizers": {k: o.state_dict() for k, o in st.optimizers.items()},
                 "torch_rng": [s["torch"] for s in states],
                 "cuda_rng": [s["cuda"] for s in states if "cuda" in s]}
        with atomic_output(run.dir / optim_name) as tmp:
            torch.save(optim, tmp)
        doc = {"stage": run.opts.stage, "step": step, "elapsed": elapsed, "finished": finished,
               "model": model_name, "optim": optim_name, "world_size": run.dist.world,
               "numpy_rng": [s["numpy"] for s in states], "config": run.cfg.to_dict(),
               "recipe": recipe(run.opts), "data": run.data_key, **extra}
        with atomic_output(run.dir / "state.json") as tmp:
            tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
        for old in list(run.dir.glob("model-*.safetensors")) + list(run.dir.glob("optim-*.pt")):
            if old.name not in (model_name, optim_name):
                old.unlink(missing_ok=True)
    run.dist.barrier()


def _init_from(run, st, folder: str) -> bool:
    """Fine-tuning: the stage's modules start from the weights in another bundle. Tensors
    that only this config has (e.g. aligned_audio's utt.slot_proj) keep their initial
    values, a module the bundle lacks starts from scratch; anything else that differs is
    refused, since it would be a different model. True when any module was loaded."""
    from .bundle import _read_safetensors

    root = Path(folder)
    if not (root / "config.json").is_file():
        raise UDEError(f"--init {folder}: not a model bundle (config.json is missing)")
    loaded = False
    for name, m in st.modules.items():
        file = root / f"{name}.safetensors"
        if not file.is_file():
            _say(run, f"note: --init bundle has no {name}; it starts from scratch")
            continue
        have, given = m.state_dict(), _read_safetensors(file)
        bad = sorted(k for k in given if k not in have or given[k].shape != have[k].shape)
        if bad:
            raise UDEError(f"--init {file}: does not fit this config ({len(bad)} tensors differ, e.g. {bad[0]})")
        m.load_state_dict(given, strict=False)
        loaded = True
        new = sorted(set(have) - set(given))
        if new:
            _say(run, f"note: {name} starts with {len(new)} new tensor(s) at their initial values ({new[0]}, ...)")
    return loaded


def _same_config(saved, cfg) -> bool:
    """A checkpoint's config against this run's UDEConfig, read back so that settings added
    since it was written (absent there, at their defaults here) do not count as a change."""
    from .config import UDEConfig

    try:
        return UDEConfig.from_dict(saved) == cfg
    except UDEError:
        return False


def _load_checkpoint(run, st, extra: dict) -> tuple[int, float]:
    """Restore the stage from state.json; returns (step, elapsed seconds)."""
    import torch
    from safetensors.torch import load_file

    file = run.dir / "state.json"
    try:
        doc = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise UDEError(f"{file}: unreadable checkpoint state ({e}); use --fresh") from e
    if not _same_config(doc.get("config"), run.cfg):
        raise UDEError(f"the {run.opts.stage} checkpoint in {run.dir} was made with another config; use --fresh")
    for k, v in extra.items():
        if doc.get(k) != v:
            raise UDEError(f"the {run.opts.stage} checkpoint in {run.dir} was trained on another VQ; use --fresh")
    if doc.get("data") != run.data_key:
        _say(run, "note: the dataset changed since the checkpoint; training goes on with the new data")
    before, now = doc.get("recipe", {}), recipe(run.opts)
    changed = [f"{k} {before[k]} -> {now[k]}" for k in RECIPE if k in before and before[k] != now[k]]
    if changed:
        _say(run, "note: resuming with other options than the checkpoint's: " + ", ".join(changed))
    try:
        tensors = load_file(str(run.dir / doc["model"]), device=str(run.dist.device))
        optim = torch.load(run.dir / doc["optim"], map_location=run.dist.device, weights_only=True)
    except Exception as e:
        raise UDEError(f"{run.dir}: unreadable checkpoint files ({type(e).__name__}: {e}); use --fresh") from e
    for name, m in st.modules.items():
        m.load_state_dict({k[len(name) + 1:]: v for k, v in tensors.items() if k.startswith(name + ".")})
    if hasattr(st, "set_buffers"):
        st.set_buffers({k[1:]: v for k, v in tensors.items() if k.startswith("@")})
    for k, o in st.optimizers.items():
        o.load_state_dict(optim["optimizers"][k])
    if doc.get("world_size") == run.dist.world:
        run.rng.bit_generator.state = doc["numpy_rng"][run.dist.rank]
        torch.set_rng_state(optim["torch_rng"][run.dist.rank].cpu())
        if run.dist.device.type == "cuda" and optim["cuda_rng"]:
            torch.cuda.set_rng_state(optim["cuda_rng"][run.dist.rank].cpu(), run.dist.device)
    else:  # another number of processes: fresh streams, still distinct per process and per resume
        run.rng = np.random.default_rng((run.opts.seed, run.dist.rank, int(doc["step"])))
        torch.manual_seed(hash((run.opts.seed, run.dist.rank, int(doc["step"]))) % (2 ** 31))
    return int(doc["step"]), float(doc.get("elapsed", 0.0))


class _Log:
    """log.csv with a fixed header per stage; rows past the checkpoint are dropped on resume."""

    def __init__(self, path: Path, stage: str, resume_step: int | None, main: bool):
        self.path, self.fields, self.main = path, ["step", "time", "lr"] + COLUMNS[stage], main
        if not main:
            return
        rows = []
        if resume_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if r.get("step", "").isdigit() and int(r["step"]) <= resume_step]
        with atomic_output(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, self.fields, extrasaction="ignore")

    def write(self, row: dict) -> None:
        if self.main:
            self.writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
            self.file.flush()

    def close(self):
        if self.main:
            self.file.close()


# --- the loop -----------------------------------------------------------------------------
def train(opts: TrainOptions) -> dict:
    """Run one stage (what `ude train` calls). Returns {"step", "finished", "stopped", "out", "log"}."""
    import torch

    from .dataset import MotionDataset

    t_start = time.monotonic()
    if opts.stage not in STAGES:
        raise UDEError(f"unknown training stage {opts.stage!r} (choose {', '.join(STAGES)})")
    for name in ("steps", "batch", "log_every"):
        if getattr(opts, name) < 1:
            raise UDEError(f"--{name.replace('_', '-')} must be at least 1")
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
    cfg = _resolve_config(opts, ds, out)

    vq_key = None
    if opts.stage in ("utt", "dmd"):
        if not (out / "vq.safetensors").is_file():
            raise UDEError(f"stage {opts.stage} needs the trained VQ in {out} (no vq.safetensors there): "
                           f"run `ude train vq --data {opts.data} --out {out}` first")
        vq_key = weights_key(out / "vq.safetensors")
        _use_bundle_stats(ds, out)
    elif opts.init:
        _use_bundle_stats(ds, Path(opts.init))  # a VQ fine-tuned on the frames it was trained on

    dist = _Dist(opts.device)
    stage_dir = out / "train" / opts.stage
    if dist.main:
        stage_dir.mkdir(parents=True, exist_ok=True)
        if opts.fresh:
            for f in list(stage_dir.glob("*.safetensors")) + list(stage_dir.glob("*.pt")) + \
                    [stage_dir / "state.json", stage_dir / "log.csv"]:
                f.unlink(missing_ok=True)
    dist.barrier()
    window = opts.window or (VQ_WINDOW if opts.stage == "vq" else cfg.window_frames)
    run = _Run(opts, dist, ds, cfg, out, stage_dir, window, opts.lr or STAGE_LR[opts.stage],
               np.random.default_rng((opts.seed, dist.rank)), dataset_key(Path(opts.data), ds.stats))
    card = _card(run)
    st = (_VQStage(run) if opts.stage == "vq" else _UTTStage(run, vq_key) if opts.stage == "utt"
          else _DMDStage(run, vq_key))
    torch.manual_seed(opts.seed * 1000 + dist.rank)  # dropout and noise differ per process
    extra = {"vq": vq_key} if vq_key else {}
    resume = (stage_dir / "state.json").is_file()
    step, elapsed0 = _load_checkpoint(run, st, extra) if resume else (0, 0.0)
    loaded = _init_from(run, st, opts.init) if opts.init and not resume else False
    # fresh: the modules hold their random initialisation, so e.g. a new codebook's unused
    # codes are revived after the first batch; a codebook given by --init has earned its
    # codes, and one batch leaves most of them unused
    fresh_start = not resume and not loaded
    log = _Log(stage_dir / "log.csv", opts.stage, step if resume else None, dist.main)
    _say(run, f"{'resuming at' if resume else 'starting'} step {step} of {opts.steps}: batch {opts.batch} "
              f"x {window} frames, {dist.world} process(es) on {dist.device}")
    try:
        result = _loop(run, st, log, step, elapsed0, fresh_start, t_start, extra)
    finally:
        log.close()
    if dist.main:
        _export(run, st.export(), card)
    dist.barrier()
    status = "finished" if result["finished"] else \
        f"stopped ({result['stopped']}; the same command resumes)"
    _say(run, f"{status} at step {result['step']}; bundle {out}, log {stage_dir / 'log.csv'}")
    return {**result, "out": str(out), "log": str(stage_dir / "log.csv")}


def _loop(run, st, log, step: int, elapsed0: float, fresh_start: bool, t_start: float, extra: dict) -> dict:
    from tqdm import tqdm

    opts, d = run.opts, run.dist
    optimizers = list(st.optimizers.values())
    meter = _Meter()
    limit = opts.time_limit * 60 if opts.time_limit else None
    tty = sys.stderr.isatty()
    bar = tqdm(total=opts.steps, initial=min(step, opts.steps), desc=f"train {opts.stage}", unit="step",
               file=sys.stderr, disable=not (d.main and opts.progress), dynamic_ncols=True,
               mininterval=0.5 if tty else 30.0)
    t_loop = time.monotonic()
    step_time, stopped, first = 0.0, None, step
    with _Stopper() as stopper:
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
                _save_checkpoint(run, st, step, elapsed0 + time.monotonic() - t_loop, False, extra)
            if stopped:
                break
        bar.close()
        finished = step >= opts.steps
        if finished:
            _save_checkpoint(run, st, step, elapsed0 + time.monotonic() - t_loop, True, extra)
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
                    "Several processes: torchrun --nproc_per_node N -m ude_core.train STAGE ...")
    _add_arguments(p)
    p.set_defaults(func=cmd_train)
    return p


def main(argv: list[str] | None = None) -> int:
    """`python -m ude_core.train STAGE ...`, the entry point for torchrun."""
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
