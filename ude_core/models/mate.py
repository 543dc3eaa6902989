"""Modality-Agnostic Transformer Encoder (MATE), paper Eq. 3.

Text word features (B, L, text_dim) or audio frames (B, L, 438) are projected to the
model width, a learnable modality token is added to every vector, the modality's own
aggregation token is prepended, positions are added, and a transformer encoder with
full self-attention (padding masked) runs over the lot. Output 0 is the global
embedding, the rest the sequence embedding; both feed the UTT.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import MATEConfig

MODALITIES = ("text", "audio")


class MATE(nn.Module):
    def __init__(self, cfg: MATEConfig, text_dim: int, audio_dim: int = 438):
        super().__init__()
        d = cfg.width
        self.cfg = cfg
        self.proj = nn.ModuleDict({
            "text": nn.Linear(text_dim, d),
            "audio": nn.Linear(audio_dim, d, bias=False),  # as released: one bias-free linear
        })
        self.modality_token = nn.Parameter(torch.randn(len(MODALITIES), d) * 0.02)
        self.agg_token = nn.Parameter(torch.randn(len(MODALITIES), d) * 0.02)
        self.pos = nn.Parameter(torch.randn(cfg.max_len, d) * 0.02)
        self.drop = nn.Dropout(cfg.dropout)
        layer = nn.TransformerEncoderLayer(d, cfg.heads, cfg.ff, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.ln = nn.LayerNorm(d)

    def forward(self, features: torch.Tensor, mask: torch.Tensor | None, modality: str):
        """features (B, L, dim), mask (B, L) True where valid (None: all valid).
        Returns (global (B, d), sequence (B, L, d), mask (B, L))."""
        if modality not in MODALITIES:
            raise ValueError(f"unknown modality {modality!r} (expected text or audio)")
        proj = self.proj[modality]
        if features.dim() != 3 or features.shape[-1] != proj.in_features:
            raise ValueError(f"MATE {modality} expects features (B, L, {proj.in_features}), "
                           f"got {tuple(features.shape)}")
        b, length, _ = features.shape
        if 1 + length > self.cfg.max_len:
            raise ValueError(f"{modality} input of {length} steps exceeds MATE's {self.cfg.max_len - 1}")
        if mask is None:
            mask = torch.ones(b, length, dtype=torch.bool, device=features.device)
        mask = mask.to(device=features.device, dtype=torch.bool)
        k = MODALITIES.index(modality)
        h = proj(features) + self.modality_token[k]
        h = torch.cat([self.agg_token[k].expand(b, 1, -1), h], dim=1) + self.pos[: 1 + length]
        keep = torch.cat([mask.new_ones(b, 1), mask], dim=1)  # the aggregation token is always valid
        # Nothing padded (audio, one prompt): no mask, which the fused encoder layer runs 2x faster.
        h = self.encoder(self.drop(h), src_key_padding_mask=None if bool(keep.all()) else ~keep)
        h = self.ln(h)
        return h[:, 0], h[:, 1:], mask
