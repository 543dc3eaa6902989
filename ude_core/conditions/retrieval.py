"""Retrieval-augmented conditioning, after ReMoDiffuse (Zhang et al., ICCV 2023).

Picking the training clips whose descriptions lie nearest a prompt's sentence embedding
already does the asked action far more often than a small generator trained for hours on
two cores. So the UTT is also shown the motion tokens of the `k` nearest training clips as
extra condition positions, and learns to borrow from them what the prompt asks for.

The index is part of a bundle's stats.safetensors (keys below): one entry per training
clip (mirrors included, music pairings not), its embedding the normalised mean of its
descriptions' sentence embeddings, its tokens `retrieval_tokens` of the clip (the
training stage decides which: ude_research/train/utt_stage.py). Entries of one original
clip (the clip and its mirror) share a group, so that training never retrieves the clip it
is learning to write, and `utt.retrieval_distinct` fills each slot from another group.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

KEYS = {"embeddings": "retrieval_embeddings", "tokens": "retrieval_tokens",
        "lengths": "retrieval_lengths", "groups": "retrieval_groups"}


def sentence_embedding(hidden: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """all-MiniLM-L6-v2's sentence vector: the mean of the valid token states, unit length.
    hidden (B, L, D), mask (B, L) -> (B, D)."""
    m = mask.to(hidden.dtype)[..., None]
    mean = (hidden * m).sum(1) / m.sum(1).clamp_min(1.0)
    return torch.nn.functional.normalize(mean.float(), dim=-1)


@dataclass
class RetrievalIndex:
    embeddings: torch.Tensor  # (N, D) unit vectors
    tokens: torch.Tensor      # (N, R) token ids, zero past each length
    lengths: torch.Tensor     # (N,) valid tokens per entry
    groups: torch.Tensor      # (N,) entries of one original clip share a group id

    def __post_init__(self):
        n = self.embeddings.shape[0]
        if not (self.tokens.shape[0] == self.lengths.shape[0] == self.groups.shape[0] == n) or n == 0:
            raise ValueError("retrieval index: embeddings, tokens, lengths and groups disagree in length")

    @classmethod
    def from_stats(cls, stats: dict) -> "RetrievalIndex | None":
        if KEYS["embeddings"] not in stats:
            return None
        return cls(stats[KEYS["embeddings"]].float(), stats[KEYS["tokens"]].long(),
                   stats[KEYS["lengths"]].long(), stats[KEYS["groups"]].long())

    def to_stats(self) -> dict:
        return {KEYS["embeddings"]: self.embeddings.half(), KEYS["tokens"]: self.tokens.short(),
                KEYS["lengths"]: self.lengths.int(), KEYS["groups"]: self.groups.int()}

    def to(self, device) -> "RetrievalIndex":
        return RetrievalIndex(*(t.to(device) for t in (self.embeddings, self.tokens, self.lengths, self.groups)))

    def nearest(self, query: torch.Tensor, k: int, exclude_groups: torch.Tensor | None = None,
                distinct: bool = False) -> torch.Tensor:
        """(B, D) unit queries -> (B, k) entry indices, nearest first; an entry whose group
        is the query's `exclude_groups` entry (B,) is never returned. distinct: each entry
        from another group than those before it, so that a clip's mirror, which shares its
        descriptions, does not take the second slot (while groups last)."""
        groups = self.groups.to(query.device)
        scores = query.float() @ self.embeddings.T.to(query.device)
        if exclude_groups is not None:
            scores = scores.masked_fill(groups[None] == exclude_groups.to(query.device)[:, None], float("-inf"))
        k = min(k, scores.shape[1])
        if not distinct:
            return scores.topk(k, dim=1).indices
        picks, rows = [], torch.arange(scores.shape[0], device=query.device)
        for _ in range(k):
            best = scores.argmax(1)
            picks.append(best)
            scores[rows, best] = float("-inf")  # never the same entry twice
            taken = groups[None] == groups[best][:, None]
            left = (torch.isfinite(scores) & ~taken).any(1, keepdim=True)
            scores = scores.masked_fill(taken & left, float("-inf"))  # another group while one is left
        return torch.stack(picks, dim=1)

    def gather(self, entries: torch.Tensor, keep: torch.Tensor | None = None):
        """(B, k) entry indices -> tokens (B, k, R) and their mask (B, k, R); rows where
        `keep` (B,) is False get an all-False mask (no retrieval for that sample)."""
        device = entries.device
        tokens = self.tokens.to(device)[entries]
        r = tokens.shape[-1]
        mask = torch.arange(r, device=device) < self.lengths.to(device)[entries][..., None]
        if keep is not None:
            mask = mask & keep.to(device)[:, None, None]
        return tokens, mask
