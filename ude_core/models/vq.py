"""Motion Quantization (MQ): a VQ-VAE over time with 1D convolutions.

x (B, T, frame_dim) -> encoder -> e (B, T/4, code_dim) -> nearest code -> q -> decoder -> x~.
Encoder: input conv, then per 2x of downsampling a stride-2 Conv1d(kernel 4) followed by
residual blocks. Decoder (as the authors' release): residual blocks, per 2x a nearest
upsample + conv, a small transformer for long-range coherence, a linear read-out.

A decoder with `beat_dims` also hears the music's beats, frame by frame (`frame_beats`),
added to its frames before the transformer. A token spans 0.2 s, and decoded from tokens
alone the body's slowest moments drift off the beat by a frame or two: real dance
pairs, encoded and decoded, score no better than random beats on the Beat Align Score
(50 ms wide). Told where the beats fall, the decoder puts those moments on them. Text
frames get zeros (or no beats at all, the same), as in its training.

Codebook upkeep: dead-code restart rather than EMA. The codebook stays an ordinary
parameter trained by the codebook loss (the paper's Eq. 2), and in training mode the
quantizer counts code usage and keeps a pool of recent encoder outputs. The training
loop calls `restart_dead_codes()` every few hundred steps (and once after the first
batch, which doubles as a data-dependent initialisation): codes unused since the last
call are moved onto random recent encoder outputs. Restarts need no extra optimiser
state and leave inference untouched; usage counters and the pool are not saved.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import FRAME_BEAT_DIMS, VQConfig
from ..motion.features import channel_weights


def frame_beats(beat_frames, frames: int) -> np.ndarray:
    """Music beat times in motion frames (fractional; sorted) -> (frames, FRAME_BEAT_DIMS)
    features per motion frame: sin and cos of the beat phase, a bump exp(-d^2 / 2) of the
    signed distance d (frames) to the nearest beat, and d times that bump, which says on
    which side of the frame the beat lies. The phase runs on one median interval beyond the
    first and last beat; fewer than two beats give zeros (no beat to follow)."""
    out = np.zeros((frames, FRAME_BEAT_DIMS), np.float32)
    beats = np.asarray(beat_frames, np.float64).reshape(-1)
    if len(beats) < 2 or frames < 1:
        return out
    period = float(np.median(np.diff(beats)))
    if period <= 0:
        return out
    reach = np.arange(1, int(frames / period) + 3)
    ext = np.concatenate([beats[0] - period * reach[::-1], beats, beats[-1] + period * reach])
    t = np.arange(frames, dtype=np.float64)
    j = np.clip(np.searchsorted(ext, t, side="right"), 1, len(ext) - 1) - 1
    phase = (t - ext[j]) / (ext[j + 1] - ext[j])
    near = np.clip(np.searchsorted(beats, t), 1, len(beats) - 1)
    d = np.where(t - beats[near - 1] < beats[near] - t, t - beats[near - 1], t - beats[near])
    bump = np.exp(-d ** 2 / 2.0)
    out[:, 0], out[:, 1] = np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)
    out[:, 2], out[:, 3] = bump, np.clip(d, -2.0, 2.0) * bump
    return out


class ResBlock(nn.Module):
    def __init__(self, width: int, dilation: int):
        super().__init__()
        self.conv1 = nn.Conv1d(width, width, 3, padding=dilation, dilation=dilation)
        self.conv2 = nn.Conv1d(width, width, 1)

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


def res_stack(width: int, depth: int, growth: int, reverse: bool = False) -> nn.Sequential:
    dilations = [growth ** i for i in range(depth)]
    # the decoder mirrors the encoder: widest context first
    return nn.Sequential(*(ResBlock(width, d) for d in (dilations[::-1] if reverse else dilations)))


class Encoder(nn.Module):
    def __init__(self, cfg: VQConfig, frame_dim: int, num_down: int):
        super().__init__()
        w = cfg.width
        layers = [nn.Conv1d(frame_dim, w, 3, padding=1), nn.ReLU()]
        for _ in range(num_down):
            layers += [nn.Conv1d(w, w, 4, stride=2, padding=1), res_stack(w, cfg.depth, cfg.dilation_growth)]
        layers += [nn.Conv1d(w, cfg.code_dim, 3, padding=1)]
        self.net = nn.Sequential(*layers)

    def forward(self, x):  # (B, T, D) -> (B, T/4, code_dim)
        return self.net(x.transpose(1, 2)).transpose(1, 2)


class Decoder(nn.Module):
    def __init__(self, cfg: VQConfig, frame_dim: int, num_up: int):
        super().__init__()
        w = cfg.width
        layers = [nn.Conv1d(cfg.code_dim, w, 3, padding=1), nn.ReLU()]
        for _ in range(num_up):
            layers += [res_stack(w, cfg.depth, cfg.dilation_growth, reverse=True),
                       nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(w, w, 3, padding=1)]
        self.convs = nn.Sequential(*layers)
        # No absolute positions: the convolutions already carry local order, and without
        # them the decoder works on any length, not only the lengths seen in training.
        layer = nn.TransformerEncoderLayer(w, cfg.dec_heads, cfg.dec_ff, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = (nn.TransformerEncoder(layer, cfg.dec_layers, enable_nested_tensor=False)
                            if cfg.dec_layers > 0 else nn.Identity())
        self.ln = nn.LayerNorm(w)
        self.out = nn.Linear(w, frame_dim)
        self.beats = None
        if cfg.beat_dims:
            # zero at first: a decoder fine-tuned to hear beats starts as the one it was
            self.beats = nn.Linear(cfg.beat_dims, w)
            nn.init.zeros_(self.beats.weight)
            nn.init.zeros_(self.beats.bias)

    def forward(self, q, beats=None):  # (B, N, code_dim), (B, 4N, beat_dims) or None -> (B, 4N, D)
        h = self.convs(q.transpose(1, 2)).transpose(1, 2)
        if self.beats is not None and beats is None:
            h = h + self.beats.bias  # no music: what zeros give, as the decoder learnt text
        elif self.beats is not None:
            if beats.shape[:2] != h.shape[:2] or beats.shape[2] != self.beats.in_features:
                raise ValueError(f"decoder beats must be (B, {h.shape[1]}, {self.beats.in_features}), "
                                 f"got {tuple(beats.shape)}")
            h = h + self.beats(beats.to(h))
        return self.out(self.ln(self.transformer(h)))


class Quantizer(nn.Module):
    def __init__(self, cfg: VQConfig):
        super().__init__()
        k, d = cfg.codebook_size, cfg.code_dim
        self.beta, self.pool_size = cfg.beta, cfg.restart_pool
        self.codebook = nn.Parameter(torch.empty(k, d).uniform_(-1.0 / k, 1.0 / k))
        # training-only state, not saved; the pool is allocated by the first training batch
        self.register_buffer("usage", torch.zeros(k), persistent=False)
        self.register_buffer("pool", torch.zeros(0, d), persistent=False)
        self.register_buffer("pool_filled", torch.zeros((), dtype=torch.long), persistent=False)

    def nearest(self, e):  # (..., d) -> (...) code indices
        flat = e.reshape(-1, e.shape[-1])
        c = self.codebook
        dist = flat.pow(2).sum(1, keepdim=True) - 2 * flat @ c.t() + c.pow(2).sum(1)[None]
        return dist.argmin(1).view(e.shape[:-1])

    def forward(self, e):
        idx = self.nearest(e.detach())
        q = F.embedding(idx, self.codebook)
        losses = {"codebook": F.mse_loss(q, e.detach()), "commit": F.mse_loss(e, q.detach())}
        if self.training:
            self._track(e.detach(), idx)
        q = e + (q - e).detach()  # straight-through: the decoder's gradient flows to the encoder
        return q, idx, losses

    @torch.no_grad()
    def _track(self, e, idx):
        self.usage += torch.bincount(idx.flatten(), minlength=self.usage.numel()).to(self.usage)
        flat = e.reshape(-1, e.shape[-1])
        size = self.pool_size
        if size == 0:
            return
        if self.pool.shape[0] != size:
            self.pool = flat.new_zeros(size, flat.shape[1])
        if len(flat) > size:
            flat = flat[torch.randperm(len(flat), device=flat.device)[:size]]
        # ring buffer: newest vectors overwrite the oldest
        start = int(self.pool_filled) % size
        pos = (torch.arange(len(flat), device=flat.device) + start) % size
        self.pool[pos] = flat
        self.pool_filled += len(flat)

    @torch.no_grad()
    def restart_dead_codes(self, min_count: float = 1.0, candidates: torch.Tensor | None = None,
                           generator: torch.Generator | None = None) -> int:
        """Move codes used fewer than `min_count` times since the last call onto recent
        encoder outputs (the tracked pool, or `candidates` (M, code_dim)). Returns how
        many codes were restarted and resets the usage counters."""
        if candidates is None:
            candidates = self.pool[: min(int(self.pool_filled), self.pool.shape[0])]
        candidates = candidates.reshape(-1, self.codebook.shape[1]).to(self.codebook)
        dead = (self.usage < min_count).nonzero().flatten()
        self.usage.zero_()
        if len(dead) == 0 or len(candidates) == 0:
            return 0
        dev = generator.device if generator is not None else candidates.device
        pick = torch.randint(len(candidates), (len(dead),), generator=generator, device=dev).to(candidates.device)
        # a little jitter so codes restarted onto the same vector can separate
        noise = torch.randn(len(dead), candidates.shape[1], generator=generator, device=dev).to(candidates)
        scale = 1e-3 * (candidates.std() + 1e-8)
        self.codebook[dead] = candidates[pick] + scale * noise
        return len(dead)


def codebook_usage(indices: torch.Tensor, codebook_size: int) -> dict[str, float]:
    """How much of the codebook `indices` use: fraction of codes used at least once and
    the perplexity of the code histogram (codebook_size when perfectly uniform)."""
    counts = torch.bincount(indices.flatten().long(), minlength=codebook_size).double()
    p = counts / counts.sum().clamp_min(1)
    entropy = -(p[p > 0] * p[p > 0].log()).sum()
    return {"num_used": int((counts > 0).sum()), "usage": float((counts > 0).double().mean()),
            "perplexity": float(entropy.exp())}


class VQVAE(nn.Module):
    def __init__(self, cfg: VQConfig, frame_dim: int, downsample: int = 4):
        super().__init__()
        if downsample < 1 or downsample & (downsample - 1):
            raise ValueError(f"VQ downsample must be a power of two, got {downsample}")
        self.cfg, self.frame_dim, self.downsample = cfg, frame_dim, downsample
        steps = int(math.log2(downsample))
        self.encoder = Encoder(cfg, frame_dim, steps)
        self.quantizer = Quantizer(cfg)
        self.decoder = Decoder(cfg, frame_dim, steps)
        # The first 3 channels are the root (rot6d: height and floor velocity; ude75: the
        # translation): the body's whole path is integrated from them. At weight 1 the
        # shipped VQ turns the train split's walking backwards (-3.1 m in 4 s) into +0.7 m.
        # A buffer outside the state dict, so bundles load whatever the weight.
        weights = torch.from_numpy(channel_weights(frame_dim, cfg.root_weight))
        self.register_buffer("channel_weights", weights, persistent=False)

    @property
    def codebook_size(self) -> int:
        return self.cfg.codebook_size

    def _check(self, x):
        if x.dim() != 3 or x.shape[-1] != self.frame_dim:
            raise ValueError(f"VQ expects motion (B, T, {self.frame_dim}), got {tuple(x.shape)}")
        if x.shape[1] == 0 or x.shape[1] % self.downsample:
            raise ValueError(f"motion length {x.shape[1]} is not a positive multiple of {self.downsample} frames")

    def embed(self, x):
        """Continuous encoder output e (B, T/4, code_dim)."""
        self._check(x)
        return self.encoder(x)

    def encode(self, x):
        """Motion (B, T, D) -> code indices (B, T/4)."""
        return self.quantizer.nearest(self.embed(x))

    def decode(self, idx, beats=None):
        """Code indices (B, N) -> motion (B, 4N, D); `beats` (B, 4N, beat_dims) from
        frame_beats, for a decoder that hears them (ignored by one that does not)."""
        if idx.dim() != 2 or idx.shape[1] == 0:
            raise ValueError(f"VQ decode expects token indices (B, N>0), got {tuple(idx.shape)}")
        if int(idx.min()) < 0 or int(idx.max()) >= self.codebook_size:
            raise ValueError(f"motion token out of range 0..{self.codebook_size - 1}")
        return self.decoder(F.embedding(idx, self.quantizer.codebook), beats)

    def decode_soft(self, probs, beats=None):
        """Code probabilities (B, N, K) -> motion: the decoder sees the expected code
        vector, so gradients reach whatever produced `probs` (the adversarial path)."""
        return self.decoder(probs @ self.quantizer.codebook, beats)

    def forward(self, x, beats=None):
        """-> (reconstruction, losses, indices); losses['loss'] is the total to minimise."""
        e = self.embed(x)
        q, idx, losses = self.quantizer(e)
        recon = self.decoder(q, beats)
        w = self.channel_weights
        losses["rec"] = ((recon - x) ** 2 * w).mean()
        losses["vel"] = (((recon[:, 1:] - recon[:, :-1]) - (x[:, 1:] - x[:, :-1])) ** 2 * w).mean() \
            if x.shape[1] > 1 else recon.new_zeros(())
        losses["loss"] = (losses["rec"] + self.cfg.vel_weight * losses["vel"]
                          + losses["codebook"] + self.cfg.beta * losses["commit"])
        return recon, losses, idx

    def restart_dead_codes(self, min_count: float = 1.0, candidates=None, generator=None) -> int:
        return self.quantizer.restart_dead_codes(min_count, candidates, generator)

    def codebook_usage(self, indices) -> dict[str, float]:
        return codebook_usage(indices, self.codebook_size)
