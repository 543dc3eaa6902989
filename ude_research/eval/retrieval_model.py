"""The contrastive motion-text evaluator behind the text-retrieval metric (paper §4.3).

A small motion encoder and a projection of frozen MiniLM sentence embeddings are
trained with InfoNCE on the *train split only*, so that a motion lands near its own
description; `ude eval` then ranks each motion's own text among itself and 60 random
test texts (the paper's 61-text protocol, reported as Top-1 and Top-5).

- Motion input, per frame (at 20 fps, after `metrics.canonical_joints`): the 24 joints
  relative to the pelvis on the floor plane (72, height kept) and the joint velocities in
  m/s (72), normalised by train-split statistics stored with the weights.
- Motion encoder: 4x temporal downsampling (two strided convs) -> dilated residual 1D
  convs -> transformer layers with sinusoidal positions -> masked mean pool -> linear, unit
  length. Trained on 2-10 s crops; a longer motion is encoded in equal windows of at most
  10 s whose embeddings are averaged.
- Text: all-MiniLM-L6-v2 hidden states mean-pooled over real tokens and L2-normalised
  (the sentence embedding that model was trained to give), then a 2-layer MLP.
- Loss: symmetric InfoNCE with a learned temperature. Many clips share one description
  (every take of "a person walks happily"), so every pair with the same text is a
  positive: the targets are spread uniformly over them instead of one-hot.

Files, in a folder (by default `assets/evaluator/`, beside the model):

    evaluator.json          {"format": "ude-evaluator", "format_version": 1, "config": ...,
                             "training": {...}}
    evaluator.safetensors   weights and the input normalisation (feat_mean, feat_std)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ude_core.motion.beats import resample_joints
from ude_research.eval import metrics
from ude_core.errors import UDEError, atomic_output

FORMAT, FORMAT_VERSION = "ude-evaluator", 1
WEIGHTS_FILE, META_FILE = "evaluator.safetensors", "evaluator.json"
EVAL_FPS = 20
INPUT_DIM = 144  # 24 local joint positions + 24 joint velocities
ProgressFn = Callable[[str, float], None]


@dataclass
class EvaluatorConfig:
    # 0.7 M parameters: on one CPU core a batch of 64 ten-second crops trains in ~0.5 s
    width: int = 128
    embed_dim: int = 128
    conv_blocks: int = 2
    layers: int = 2
    heads: int = 4
    dropout: float = 0.1
    text_encoder: str = "minilm-l6-v2"
    text_dim: int = 384
    fps: int = EVAL_FPS
    window: int = 200  # longest training crop; longer motions are encoded window by window


@dataclass
class EvaluatorTrainOptions:
    steps: int = 2000
    batch: int = 64
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: int = 100
    min_frames: int = 40  # random training crops: 2 s to the config's window (10 s)
    max_frames: int | None = None  # default: config.window
    seed: int = 0
    time_limit: float | None = None  # seconds; stop early and save
    device: str = "cpu"


# --- inputs --------------------------------------------------------------------------------

def motion_inputs(joints: np.ndarray, fps: float = EVAL_FPS) -> np.ndarray:
    """(T, 144) float32 per-frame input of world joints (T, 24, 3)."""
    j = metrics.canonical_joints(joints)
    local = j - j[:, :1] * np.array([1.0, 0.0, 1.0])
    vel = np.gradient(j, axis=0) * fps if len(j) >= 2 else np.zeros_like(j)
    return np.concatenate([local.reshape(len(j), -1), vel.reshape(len(j), -1)], 1).astype(np.float32)


def dataset_motion(ds, clip):
    """A dataset clip as a Motion at 20 fps, turned to face +Z at frame 0."""
    from ude_research.data.dataset import face_forward
    from ude_core.motion.features import decode

    return decode(face_forward(ds.clip_features(clip), ds.frame_repr), ds.frame_repr, fps=EVAL_FPS)


def dataset_joints(ds, clip) -> np.ndarray:
    """World joints (T, 24, 3) at 20 fps of a dataset clip, turned to face +Z at frame 0."""
    return dataset_motion(ds, clip).joints().astype(np.float64)


def pooled_text_embeddings(encoder, texts: list[str], batch: int = 128) -> np.ndarray:
    """(N, dim) mean-pooled, unit-length sentence embeddings from a word-level encoder."""
    out = []
    for i in range(0, len(texts), batch):
        hidden, mask = encoder.encode(list(texts[i:i + batch]))
        m = mask.to(hidden.dtype)[..., None].cpu()
        pooled = (hidden.cpu() * m).sum(1) / m.sum(1).clamp(min=1.0)
        out.append(F.normalize(pooled.float(), dim=-1).numpy())
    return np.concatenate(out) if out else np.zeros((0, getattr(encoder, "dim", 0)), np.float32)


# --- the networks --------------------------------------------------------------------------

class _ConvBlock(nn.Module):
    def __init__(self, width: int, dilation: int, dropout: float):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.conv1 = nn.Conv1d(width, width, 5, padding=2 * dilation, dilation=dilation)
        self.conv2 = nn.Conv1d(width, width, 1)
        self.drop = nn.Dropout(dropout)

    def forward(self, x):  # (B, T, C)
        h = self.norm(x).transpose(1, 2)
        h = self.conv2(F.gelu(self.conv1(h))).transpose(1, 2)
        return x + self.drop(h)


class MotionEncoder(nn.Module):
    def __init__(self, cfg: EvaluatorConfig):
        super().__init__()
        w = cfg.width
        self.convs = nn.ModuleList(_ConvBlock(w, 2 ** i, cfg.dropout) for i in range(cfg.conv_blocks))
        self.down = nn.Sequential(nn.Conv1d(INPUT_DIM, w, 4, stride=2, padding=1), nn.GELU(),
                                  nn.Conv1d(w, w, 4, stride=2, padding=1))
        layer = nn.TransformerEncoderLayer(w, cfg.heads, 2 * w, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.ln = nn.LayerNorm(w)
        self.out = nn.Linear(w, cfg.embed_dim)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """x (B, T, 144) normalised, lengths (B,) -> (B, embed) unit vectors."""
        from ude_core.models.dmd import sinusoid

        t = x.shape[1]
        pad = (-t) % 4
        x = F.pad(x, (0, 0, 0, pad))
        valid = torch.arange(t + pad, device=x.device)[None] < lengths[:, None]
        # downsample first: the convs and attention then run on a quarter of the frames
        h = self.down((x * valid[..., None]).transpose(1, 2)).transpose(1, 2)
        keep = torch.arange(h.shape[1], device=x.device)[None] < (lengths[:, None] + 3) // 4
        for block in self.convs:
            h = block(h * keep[..., None])
        h = h + sinusoid(torch.arange(h.shape[1], device=x.device), h.shape[-1])
        h = self.ln(self.encoder(h, src_key_padding_mask=~keep))
        k = keep[..., None].to(h.dtype)
        pooled = (h * k).sum(1) / k.sum(1).clamp(min=1.0)
        return F.normalize(self.out(pooled), dim=-1)


class ContrastiveEvaluator(nn.Module):
    def __init__(self, cfg: EvaluatorConfig):
        super().__init__()
        self.cfg = cfg
        self.motion = MotionEncoder(cfg)
        self.text = nn.Sequential(nn.Linear(cfg.text_dim, cfg.width), nn.GELU(),
                                  nn.Linear(cfg.width, cfg.embed_dim))
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))
        self.register_buffer("feat_mean", torch.zeros(INPUT_DIM))
        self.register_buffer("feat_std", torch.ones(INPUT_DIM))

    def encode_motion(self, x, lengths):
        return self.motion((x - self.feat_mean) / self.feat_std, lengths)

    def encode_text(self, pooled):
        return F.normalize(self.text(pooled), dim=-1)


def _batch(inputs: list[np.ndarray], device) -> tuple[torch.Tensor, torch.Tensor]:
    t = max(len(x) for x in inputs)
    out = np.zeros((len(inputs), t, INPUT_DIM), np.float32)
    for i, x in enumerate(inputs):
        out[i, :len(x)] = x
    lengths = torch.tensor([len(x) for x in inputs], dtype=torch.long, device=device)
    return torch.from_numpy(out).to(device), lengths


# --- the evaluator as used by `ude eval` ---------------------------------------------------

class Evaluator:
    """A trained ContrastiveEvaluator plus its text encoder (loaded on first use)."""

    def __init__(self, model: ContrastiveEvaluator, meta: dict | None = None, text_encoder=None,
                 path: Path | None = None):
        self.model = model.eval()
        self.config = model.cfg
        self.meta = meta or {}
        self.path = path
        self._text_encoder = text_encoder

    @property
    def text_encoder(self):
        if self._text_encoder is None:
            from ude_core.conditions.text import load_text_encoder

            self._text_encoder = load_text_encoder(self.config.text_encoder)
        if self._text_encoder.id != self.config.text_encoder:
            raise UDEError(f"evaluator was trained with text encoder {self.config.text_encoder} "
                           f"but {self._text_encoder.id} was given")
        return self._text_encoder

    def encode_motions(self, joints: list[np.ndarray], fps: float = EVAL_FPS, batch: int = 32) -> np.ndarray:
        """(N, embed) unit vectors of world-joint motions (T, 24, 3) at `fps`. A motion longer
        than the training window is cut into equal windows whose embeddings are averaged,
        so the encoder only ever sees lengths it was trained on."""
        if abs(fps - self.config.fps) > 1e-6:
            joints = [resample_joints(j, fps, self.config.fps) for j in joints]
        device = next(self.model.parameters()).device
        pieces, owner = [], []
        for i, j in enumerate(joints):
            x = motion_inputs(j, self.config.fps)
            parts = -(-len(x) // self.config.window)
            for chunk in np.array_split(x, parts):
                pieces.append(chunk)
                owner.append(i)
        order = np.argsort([len(x) for x in pieces], kind="stable")  # similar lengths together
        emb = np.zeros((len(pieces), self.config.embed_dim), np.float32)
        with torch.inference_mode():
            for i in range(0, len(order), batch):
                idx = order[i:i + batch]
                x, lengths = _batch([pieces[k] for k in idx], device)
                emb[idx] = self.model.encode_motion(x, lengths).cpu().numpy()
        out = np.zeros((len(joints), self.config.embed_dim), np.float32)
        np.add.at(out, np.asarray(owner, dtype=np.int64), emb)
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)

    def encode_pooled(self, pooled: np.ndarray) -> np.ndarray:
        device = next(self.model.parameters()).device
        with torch.inference_mode():
            t = torch.as_tensor(np.asarray(pooled, np.float32), device=device)
            return self.model.encode_text(t).cpu().numpy()

    def encode_texts(self, texts: list[str]) -> np.ndarray:
        return self.encode_pooled(pooled_text_embeddings(self.text_encoder, texts))

    def save(self, folder: str | Path) -> Path:
        return save_evaluator(folder, self.model, self.meta)


def save_evaluator(folder: str | Path, model: ContrastiveEvaluator, meta: dict) -> Path:
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_output(folder / WEIGHTS_FILE) as tmp:
        save_file(state, str(tmp), metadata={"format": FORMAT})
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION,
           "config": dataclasses.asdict(model.cfg), **meta}
    with atomic_output(folder / META_FILE) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return folder


def load_evaluator(folder: str | Path, text_encoder=None, device: str = "cpu") -> Evaluator:
    from safetensors.torch import load_file

    folder = Path(folder)
    meta_file, weights = folder / META_FILE, folder / WEIGHTS_FILE
    if not meta_file.is_file() or not weights.is_file():
        raise UDEError(f"{folder}: no evaluator here (needs {META_FILE} and {WEIGHTS_FILE}; "
                       "make one with `ude eval train-evaluator`)")
    try:
        doc = json.loads(meta_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UDEError(f"{meta_file}: unreadable ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise UDEError(f"{meta_file} is not a UDE evaluator file")
    if doc.get("format_version") != FORMAT_VERSION:
        raise UDEError(f"{meta_file}: evaluator format version {doc.get('format_version')!r} is not "
                       f"supported (this version reads {FORMAT_VERSION})")
    raw = doc.get("config")
    known = {f.name for f in dataclasses.fields(EvaluatorConfig)}
    if not isinstance(raw, dict) or set(raw) - known:
        raise UDEError(f"{meta_file}: bad evaluator config")
    cfg = EvaluatorConfig(**raw)
    model = ContrastiveEvaluator(cfg)
    try:
        model.load_state_dict(load_file(str(weights)), strict=True)
    except Exception as e:
        raise UDEError(f"{weights}: does not match {META_FILE} or is corrupt "
                       f"({' '.join(str(e).split())[:160]})") from None
    meta = {k: v for k, v in doc.items() if k not in ("format", "format_version", "config")}
    return Evaluator(model.to(device), meta, text_encoder, folder)


# --- training ------------------------------------------------------------------------------

def split_key(ds, split: str = "train") -> str:
    """Short hash of a split's clip names and lengths: which data an evaluator saw."""
    h = hashlib.sha256()
    for c in sorted(ds.split(split), key=lambda c: c.name):
        h.update(f"{c.name}\0{c.length}\0{'|'.join(c.texts)}\n".encode())
    return h.hexdigest()[:16]


def _text_clips(ds, split: str):
    return [c for c in ds.split(split) if c.texts and c.length >= 4]


def train_evaluator(ds, out: str | Path | None, config: EvaluatorConfig | None = None,
                    options: EvaluatorTrainOptions | None = None, text_encoder=None,
                    progress: ProgressFn | None = None) -> Evaluator:
    """Train on the train split's clips with texts; save to `out` (unless None)."""
    from ude_research.data.dataset import MotionDataset

    if not isinstance(ds, MotionDataset):
        ds = MotionDataset.load(ds)
    config = config or EvaluatorConfig()
    o = options or EvaluatorTrainOptions()
    if o.steps < 1 or o.batch < 2:
        raise UDEError("evaluator training needs steps >= 1 and batch >= 2")
    max_frames = min(o.max_frames or config.window, config.window)
    min_frames = min(o.min_frames, max_frames)
    progress = progress or (lambda stage, fraction: None)
    clips = _text_clips(ds, "train")
    if len({t for c in clips for t in c.texts}) < 2:
        raise UDEError(f"{ds.root}: the train split needs clips with at least two different texts "
                       "to train the retrieval evaluator")
    if text_encoder is None:
        from ude_core.conditions.text import load_text_encoder

        text_encoder = load_text_encoder(config.text_encoder)
    if text_encoder.id != config.text_encoder:
        raise UDEError(f"evaluator config names {config.text_encoder} but {text_encoder.id} was given")

    progress("evaluator: reading motion", 0.0)
    joints = [dataset_joints(ds, c) for c in clips]
    texts = sorted({t for c in clips for t in c.texts})
    index = {t: i for i, t in enumerate(texts)}
    clip_texts = [[index[t] for t in c.texts] for c in clips]
    progress("evaluator: encoding texts", 0.0)
    pooled = torch.from_numpy(pooled_text_embeddings(text_encoder, texts))

    torch.manual_seed(o.seed)
    rng = np.random.default_rng(o.seed)
    model = ContrastiveEvaluator(config)
    sample = np.concatenate([motion_inputs(j) for j in joints[:: max(1, len(joints) // 500)]])
    model.feat_mean.copy_(torch.from_numpy(sample.mean(0)))
    model.feat_std.copy_(torch.from_numpy(np.maximum(sample.std(0), 1e-3)))
    device = torch.device(o.device)
    model.to(device).train()
    pooled = pooled.to(device)
    optim = torch.optim.AdamW(model.parameters(), lr=o.lr, weight_decay=o.weight_decay)

    start, losses, accs, step = time.monotonic(), [], [], 0
    for step in range(1, o.steps + 1):
        lr = o.lr * min(1.0, step / max(1, o.warmup)) * 0.5 * (1 + math.cos(math.pi * step / o.steps))
        for g in optim.param_groups:
            g["lr"] = lr
        picks = rng.integers(0, len(clips), o.batch)
        n = int(rng.integers(min_frames, max_frames + 1))
        inputs, tids = [], []
        for k in picks:
            m = min(n, len(joints[k]))
            s = int(rng.integers(0, len(joints[k]) - m + 1))
            inputs.append(motion_inputs(joints[k][s:s + m]))
            tids.append(clip_texts[k][int(rng.integers(0, len(clip_texts[k])))])
        x, lengths = _batch(inputs, device)
        tids_t = torch.tensor(tids, device=device)
        m_emb = model.encode_motion(x, lengths)
        t_emb = model.encode_text(pooled[tids_t])
        logits = model.logit_scale.clamp(max=math.log(100.0)).exp() * m_emb @ t_emb.T
        same = (tids_t[:, None] == tids_t[None, :]).float()
        loss = 0.5 * (F.cross_entropy(logits, same / same.sum(1, keepdim=True))
                      + F.cross_entropy(logits.T, same / same.sum(0, keepdim=True).T))
        optim.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()
        losses.append(loss.item())
        accs.append(float((same.gather(1, logits.argmax(1, keepdim=True)) > 0).float().mean()))
        progress("evaluator: training", step / o.steps)
        if o.time_limit is not None and time.monotonic() - start > o.time_limit:
            break

    model.eval().cpu()
    tail = max(1, min(100, len(losses) // 5))
    meta = {"training": {
        "data": ds.root.name, "split": "train", "split_key": split_key(ds, "train"),
        "clips": len(clips), "texts": len(texts), "steps": step, "batch": o.batch,
        "seconds": round(time.monotonic() - start, 1), "seed": o.seed,
        "loss": round(float(np.mean(losses[-tail:])), 4),
        "batch_top1": round(float(np.mean(accs[-tail:])), 4),
        "options": dataclasses.asdict(o)}}
    evaluator = Evaluator(model, meta, text_encoder)
    val = _text_clips(ds, "val")
    if len({c.texts[0] for c in val}) >= 2:
        meta["training"]["val"] = validation_retrieval(evaluator, ds, val, seed=o.seed)
    if out is not None:
        save_evaluator(out, model, meta)
        evaluator.path = Path(out)
    return evaluator


def validation_retrieval(evaluator: Evaluator, ds, clips, seed: int = 0, count: int = 61) -> dict:
    """Top-1/Top-5 of real clips against their own first text (the eval protocol)."""
    pool = sorted({t for c in clips for t in c.texts})
    index = {t: i for i, t in enumerate(pool)}
    cands = metrics.retrieval_candidates([index[c.texts[0]] for c in clips],
                                         [{index[t] for t in c.texts} for c in clips],
                                         len(pool), count, np.random.default_rng(seed))
    m = evaluator.encode_motions([dataset_joints(ds, c) for c in clips])
    t = evaluator.encode_texts(pool)
    sims = np.einsum("nd,ncd->nc", m, t[cands])
    acc = metrics.retrieval_accuracy(sims)
    return {"clips": len(clips), "candidates": int(cands.shape[1]), "top1": round(acc[1], 4),
            "top5": round(acc[5], 4)}
