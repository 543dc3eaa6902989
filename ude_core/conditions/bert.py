"""A BERT encoder in plain torch, for all-MiniLM-L6-v2's word features.

The text condition needs only BERT's last hidden states, computed the way Hugging Face's
`BertModel` computes them in eval mode (absolute positions, post-LayerNorm blocks, exact
GELU), from the same `config.json` and `model.safetensors`. Loading it takes a fraction of
a second where importing transformers for it took seconds, and a Blender install needs
only torch, safetensors and tokenizers for it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import UDEError


@dataclass(frozen=True)
class BertConfig:
    vocab_size: int = 30522
    hidden_size: int = 384
    num_hidden_layers: int = 6
    num_attention_heads: int = 12
    intermediate_size: int = 1536
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    layer_norm_eps: float = 1e-12

    @classmethod
    def from_file(cls, path: Path) -> "BertConfig":
        doc = json.loads(path.read_text(encoding="utf-8"))
        # only the plain BERT this module implements: anything else would load and be wrong
        for key, want in (("model_type", "bert"), ("hidden_act", "gelu"), ("position_embedding_type", "absolute")):
            if doc.get(key, want) != want:
                raise UDEError(f"{path}: {key} {doc.get(key)!r} is not supported (a plain BERT needs {want!r})")
        return cls(**{k: doc[k] for k in cls.__dataclass_fields__ if k in doc})


class BertLayer(nn.Module):
    """One post-LayerNorm block: self-attention, then the feed-forward, each with a residual."""

    def __init__(self, w: dict[str, torch.Tensor], cfg: BertConfig):
        super().__init__()
        self.heads, self.eps = cfg.num_attention_heads, cfg.layer_norm_eps
        for name, tensor in w.items():  # the checkpoint's tensors as they are: nothing to initialise
            self.register_buffer(name.replace(".", "_"), tensor)

    def forward(self, x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape

        def split(t):
            return t.view(b, n, self.heads, d // self.heads).transpose(1, 2)

        q = split(F.linear(x, self.query_weight, self.query_bias))
        k = split(F.linear(x, self.key_weight, self.key_bias))
        v = split(F.linear(x, self.value_weight, self.value_bias))
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=keep[:, None, None, :])
        a = F.linear(a.transpose(1, 2).reshape(b, n, d), self.attn_out_weight, self.attn_out_bias)
        x = F.layer_norm(x + a, (d,), self.attn_norm_weight, self.attn_norm_bias, self.eps)
        h = F.linear(F.gelu(F.linear(x, self.ff_in_weight, self.ff_in_bias)), self.ff_out_weight, self.ff_out_bias)
        return F.layer_norm(x + h, (d,), self.ff_norm_weight, self.ff_norm_bias, self.eps)


class Bert(nn.Module):
    """Token ids (B, N) and their mask (B, N) -> last hidden states (B, N, hidden_size)."""

    def __init__(self, state: dict[str, torch.Tensor], cfg: BertConfig):
        super().__init__()
        self.cfg = cfg
        for name in ("word.weight", "position.weight", "token_type.weight", "norm.weight", "norm.bias"):
            self.register_buffer(name.replace(".", "_"), state[name])
        self.layers = nn.ModuleList(
            BertLayer({k.split(".", 2)[2]: v for k, v in state.items() if k.startswith(f"layers.{i}.")}, cfg)
            for i in range(cfg.num_hidden_layers))

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        positions = torch.arange(ids.shape[1], device=ids.device)
        # one segment: token type 0 everywhere, as a single sentence is encoded
        x = F.embedding(ids, self.word_weight) + self.position_weight[positions][None] + self.token_type_weight[0]
        x = F.layer_norm(x, (self.cfg.hidden_size,), self.norm_weight, self.norm_bias, self.cfg.layer_norm_eps)
        keep = mask.bool()
        for layer in self.layers:
            x = layer(x, keep)
        return x


# Hugging Face's parameter names, per layer and for the embeddings, and ours.
_LAYER_NAMES = {
    "attention.self.query": "query", "attention.self.key": "key", "attention.self.value": "value",
    "attention.output.dense": "attn_out", "attention.output.LayerNorm": "attn_norm",
    "intermediate.dense": "ff_in", "output.dense": "ff_out", "output.LayerNorm": "ff_norm",
}
_EMBEDDING_NAMES = {"word_embeddings": "word", "position_embeddings": "position",
                    "token_type_embeddings": "token_type", "LayerNorm": "norm"}


def _our_name(name: str) -> str | None:
    """Our parameter name for a checkpoint's, or None for what we do not use (the pooler)."""
    parts = name.removeprefix("bert.").split(".")
    if parts[0] == "embeddings" and parts[1] in _EMBEDDING_NAMES:
        return f"{_EMBEDDING_NAMES[parts[1]]}.{parts[-1]}"
    if parts[0] == "encoder" and parts[1] == "layer":
        inner = ".".join(parts[3:-1])
        if inner in _LAYER_NAMES:
            return f"layers.{parts[2]}.{_LAYER_NAMES[inner]}.{parts[-1]}"
    return None


def load_bert(folder: str | Path) -> Bert:
    """A Bert in eval mode from a Hugging Face BERT folder (config.json, model.safetensors)."""
    from safetensors.torch import load_file

    folder = Path(folder)
    cfg = BertConfig.from_file(folder / "config.json")
    state = {}
    for name, tensor in load_file(str(folder / "model.safetensors")).items():
        ours = _our_name(name)
        if ours is not None:
            state[ours] = tensor.float()
    wanted = {"word.weight", "position.weight", "token_type.weight", "norm.weight", "norm.bias"}
    wanted |= {f"layers.{i}.{m}.{p}" for i in range(cfg.num_hidden_layers) for m in _LAYER_NAMES.values()
               for p in ("weight", "bias")}
    missing = sorted(wanted - set(state))
    if missing:
        raise UDEError(f"{folder / 'model.safetensors'}: no weights for {', '.join(missing[:4])}"
                       f"{' ...' if len(missing) > 4 else ''}")
    return Bert(state, cfg).eval()
