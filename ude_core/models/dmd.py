"""Diffusion Motion Decoder (DMD, paper 3.4 and Fig. 7): tokens -> motion, with diversity.

Token transformer encoder: token embedding + positions -> transformer -> max-pool over
time: one condition vector per token sequence. Diffusion transformer decoder: the
condition plus the timestep embedding form one token prepended to the projected noisy
frames (+ positions); the transformer's frame outputs are the prediction.

The network outputs what the config's `prediction` says (epsilon as in the paper, x0 or
v): `GaussianDiffusion` built from the same config knows which.

`frame_condition` (not in the paper; the default config) also adds each token's encoder
output to the frames that token covers, interpolated linearly between token centres (a
step every token would be a step in the motion). The pooled vector alone has to describe
a whole 8 s clip, which a network learns only from far more data and steps than two CPU
cores give; with the tokens under their frames it learns where each movement goes at once.

The condition is computed once per token sequence and reused at every reverse step:
`denoiser(tokens)` returns a closure for `GaussianDiffusion`'s samplers. Positions are
sinusoidal so no length is built in, but the single pooled vector has to describe the
whole clip, so decode in windows of the training length (160 frames).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn as nn

from .config import DMDConfig
from ..motion.features import channel_weights


def sinusoid(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """(...,) positions or timesteps -> (..., dim) sine/cosine features."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=positions.device, dtype=torch.float32) / half)
    ang = positions.float()[..., None] * freqs
    emb = torch.cat([ang.sin(), ang.cos()], dim=-1)
    return nn.functional.pad(emb, (0, dim - 2 * half))


def encoder(cfg: DMDConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, cfg.ff, cfg.dropout, activation="gelu",
                                       batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class Condition(NamedTuple):
    pooled: torch.Tensor            # (B, d): the paper's one vector per token sequence
    per_frame: torch.Tensor | None  # (B, N * frames_per_token, d) when frame_condition, else None


class DMD(nn.Module):
    def __init__(self, cfg: DMDConfig, frame_dim: int, codebook_size: int, frames_per_token: int = 4):
        super().__init__()
        d = cfg.width
        self.cfg, self.frame_dim, self.codebook_size = cfg, frame_dim, codebook_size
        self.frames_per_token = frames_per_token
        self.tok_emb = nn.Embedding(codebook_size, d)
        self.token_encoder = encoder(cfg, cfg.enc_layers)
        self.token_ln = nn.LayerNorm(d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.frame_in = nn.Linear(frame_dim, d)
        self.decoder = encoder(cfg, cfg.dec_layers)
        self.out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, frame_dim))
        # the loss weights of the frame channels (root_weight: see vq.py); not saved
        weights = torch.from_numpy(channel_weights(frame_dim, cfg.root_weight))
        self.register_buffer("channel_weights", weights, persistent=False)

    def condition(self, tokens: torch.Tensor) -> Condition:
        """Token sequence (B, N) -> its Condition."""
        if tokens.dim() != 2 or tokens.shape[1] == 0:
            raise ValueError(f"DMD expects tokens (B, N>0), got {tuple(tokens.shape)}")
        if int(tokens.min()) < 0 or int(tokens.max()) >= self.codebook_size:
            raise ValueError(f"motion token out of range 0..{self.codebook_size - 1}")
        pos = torch.arange(tokens.shape[1], device=tokens.device)
        h = self.token_ln(self.token_encoder(self.tok_emb(tokens) + sinusoid(pos, self.cfg.width)))
        if not self.cfg.frame_condition:
            return Condition(h.max(dim=1).values, None)
        under = nn.functional.interpolate(h.transpose(1, 2), scale_factor=self.frames_per_token,
                                          mode="linear", align_corners=False).transpose(1, 2)
        return Condition(h.max(dim=1).values, under)

    def denoise(self, x_t: torch.Tensor, t: torch.Tensor, cond: Condition) -> torch.Tensor:
        """Noisy frames (B, T, D), steps (B,), condition of batch B or 1 -> eps or x0 (B, T, D)."""
        if x_t.dim() != 3 or x_t.shape[-1] != self.frame_dim:
            raise ValueError(f"DMD expects frames (B, T, {self.frame_dim}), got {tuple(x_t.shape)}")
        b, length, _ = x_t.shape
        head = (self.time_mlp(sinusoid(t, self.cfg.width)) + cond.pooled.expand(b, -1))[:, None]
        pos = torch.arange(length, device=x_t.device)
        frames = self.frame_in(x_t) + sinusoid(pos, self.cfg.width)
        if cond.per_frame is not None:
            if cond.per_frame.shape[1] != length:
                raise ValueError(f"DMD: {cond.per_frame.shape[1] // self.frames_per_token} tokens cover "
                               f"{cond.per_frame.shape[1]} frames, not {length}")
            frames = frames + cond.per_frame.expand(b, -1, -1)
        h = self.decoder(torch.cat([head, frames], dim=1))
        return self.out(h[:, 1:])

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        return self.denoise(x_t, t, self.condition(tokens))

    def denoiser(self, tokens: torch.Tensor):
        """A sampler's model_fn(x_t, t) for these tokens, with the condition computed once.
        A (1, N) token sequence serves any number of samples."""
        cond = self.condition(tokens)
        return lambda x_t, t: self.denoise(x_t, t, cond)

    @torch.no_grad()
    def sample(self, tokens: torch.Tensor, diffusion, num_samples: int = 1,
               sampler: str | None = None, steps: int | None = None, eta: float = 0.0, generator=None,
               progress=None, cancel=None) -> torch.Tensor:
        """Tokens (B, N) -> motion (B * num_samples, N * frames_per_token, D), sample-major
        within each token sequence; sampler/steps default to the config's."""
        was_training = self.training
        self.eval()
        try:
            sampler = sampler or self.cfg.sampler
            steps = steps or self.cfg.sample_steps
            c = self.condition(tokens)
            cond = Condition(*(None if v is None else v.repeat_interleave(num_samples, dim=0) for v in c))
            shape = (cond.pooled.shape[0], tokens.shape[1] * self.frames_per_token, self.frame_dim)
            kw = dict(generator=generator, device=tokens.device, progress=progress, cancel=cancel)
            if sampler == "ddim":
                kw["eta"] = eta
            return diffusion.sample(lambda x_t, t: self.denoise(x_t, t, cond), shape, sampler, steps, **kw)
        finally:
            self.train(was_training)
