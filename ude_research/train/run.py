"""A training run: its processes and devices, its data and config, and its bundle."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError, atomic_output
from ude_research.train.options import TrainOptions


def digest_file(h, path: Path) -> None:
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)


def dataset_key(root: Path, stats: dict) -> str:
    """Changes whenever the dataset's clips or the statistics its frames are normalised
    with (`stats`, those in use) change."""
    h = hashlib.sha256()
    digest_file(h, root / "clips.json")
    for k in sorted(stats):
        h.update(k.encode() + np.ascontiguousarray(stats[k], np.float32).tobytes())
    for name in ("motion.npy", "audio.npy"):
        h.update(f"{name}:{(root / name).stat().st_size if (root / name).exists() else -1};".encode())
    return h.hexdigest()[:16]


def use_bundle_stats(ds, out: Path) -> None:
    """The utt and dmd stages normalise with the bundle's statistics (a VQ fine-tuned with
    --init, with the init bundle's), those its VQ was trained with, even when the dataset
    was rebuilt since (a rebuild with more music shifts them): otherwise the VQ would
    tokenise frames it never saw, and the bundle's statistics would be replaced under its
    other modules at export."""
    from ude_core.models.bundle import _read_safetensors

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


class Meter:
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


class Stopper:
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


class Dist:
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



def say(run, msg: str) -> None:
    if run.dist.main and run.opts.progress:
        print(f"ude train {run.opts.stage}: {msg}", file=sys.stderr, flush=True)


def make_optimizer(module, lr: float, weight_decay: float, betas=(0.9, 0.99)):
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


def optimizer_step(loss, module, optimizer, clip: float) -> None:
    import torch

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip > 0:
        torch.nn.utils.clip_grad_norm_(module.parameters(), clip)
    optimizer.step()


# --- the run: data, config, bundle --------------------------------------------------------
@dataclass
class Run:
    opts: TrainOptions
    dist: Dist
    ds: object           # MotionDataset
    cfg: object          # UDEConfig
    out: Path
    dir: Path            # out/train/<stage>
    window: int
    lr: float
    rng: np.random.Generator
    data_key: str


def resolve_config(opts: TrainOptions, ds, out: Path):
    from ude_core.models.bundle import load_bundle
    from ude_core.models.config import UDEConfig, config_by_name
    from ude_core.motion.features import FRAME_DIMS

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


def model_card(run) -> str:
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


def export_stage(run, modules: dict, card: str, extra_stats: dict | None = None) -> None:
    """Write this stage's `modules` into the bundle at --out; the other modules stay as they are.
    `extra_stats` (the UTT's retrieval index) joins the dataset's normalisation; a bundle's
    earlier ones are kept, unless a new VQ makes their tokens meaningless (a VQ trained with
    --decoder-only keeps its tokens).

    save_bundle replaces its whole folder, which would take train/ with it, so the stage's
    files are built as a bundle beside the training state and moved in one by one (each
    move atomic; config.json, identical for every stage, last)."""
    from ude_core.models.bundle import default_stats, save_bundle

    from ude_core.models.bundle import _read_safetensors

    stats = default_stats(run.cfg)
    old = run.out / "stats.safetensors"
    if old.is_file() and ("vq" not in modules or run.opts.decoder_only):  # --decoder-only keeps the tokens
        stats.update({k: v for k, v in _read_safetensors(old).items() if k.startswith("retrieval_")})
    stats.update({k: np.asarray(v, np.float32) for k, v in run.ds.stats.items()})
    stats.update(extra_stats or {})
    staging = run.out / "train" / ".export"
    shutil.rmtree(staging, ignore_errors=True)
    save_bundle(staging, run.cfg, modules, stats, card)
    for name in [f"{m}.safetensors" for m in modules] + ["stats.safetensors", "MODEL_CARD.md", "config.json"]:
        os.replace(staging / name, run.out / name)
    shutil.rmtree(staging, ignore_errors=True)
