"""Conditional PatchGAN discriminator (paper 3.3, Fig. 6 top).

Motion (B, T, frame_dim) -> 1D convs downsample 4x -> + Linear(global embedding) ->
two-layer transformer -> one validity score per 4-frame patch (B, T/4).

In training the generator side is UTT logits -> softmax (or Gumbel-softmax) ->
`VQVAE.decode_soft` -> motion, so the adversarial gradient reaches UTT and MATE
through the soft code mixture; the released code does not say how it did this.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import UTTConfig


class Discriminator(nn.Module):
    def __init__(self, cfg: UTTConfig, frame_dim: int, cond_dim: int, downsample: int = 4):
        super().__init__()
        d = cfg.disc_width
        self.frame_dim, self.downsample = frame_dim, downsample
        convs, ch = [], frame_dim
        for _ in range(int(math.log2(downsample))):
            convs += [nn.Conv1d(ch, d, 4, stride=2, padding=1), nn.LeakyReLU(0.2)]
            ch = d
        convs += [nn.Conv1d(ch, d, 3, padding=1)]
        self.convs = nn.Sequential(*convs)
        self.glob_proj = nn.Linear(cond_dim, d)
        layer = nn.TransformerEncoderLayer(d, cfg.disc_heads, 2 * d, 0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.disc_layers, enable_nested_tensor=False)
        self.ln = nn.LayerNorm(d)
        self.score = nn.Linear(d, 1)

    def forward(self, motion: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        """motion (B, T, frame_dim), glob (B, cond_dim) -> patch scores (B, T/4), logits."""
        if motion.dim() != 3 or motion.shape[-1] != self.frame_dim or motion.shape[1] % self.downsample:
            raise ValueError(f"discriminator expects motion (B, 4k, {self.frame_dim}), got {tuple(motion.shape)}")
        h = self.convs(motion.transpose(1, 2)).transpose(1, 2) + self.glob_proj(glob)[:, None]
        return self.score(self.ln(self.transformer(h))).squeeze(-1)


def discriminator_loss(real_scores: torch.Tensor, fake_scores: torch.Tensor) -> torch.Tensor:
    """Non-saturating GAN loss for D, averaged over patches."""
    return F.softplus(-real_scores).mean() + F.softplus(fake_scores).mean()


def generator_loss(fake_scores: torch.Tensor) -> torch.Tensor:
    """Non-saturating GAN loss for the generator (MATE + UTT), weighted by cfg.adv_weight."""
    return F.softplus(-fake_scores).mean()
