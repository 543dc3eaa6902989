r"""Unified Token Transformer (UTT): a GPT that writes motion tokens given a condition.

Input sequence (paper 3.3, Fig. 6):

    [ glob', seq_1 .. seq_L,  start, tok_1 .. tok_{n-1} ]
      \------ condition -----/ \------- motion ---------/

glob' = Linear(z) + Linear(glob) is the noise-injection branch (z ~ U(-0.1, 0.1) in the
authors' demo). The condition is fully visible: its positions attend to each other
(padding excluded) and every motion position attends to all of it. Motion positions are
causal among themselves and the condition never sees them. The vocabulary is the
codebook plus one start token; there is no end token, the caller chooses the length.

With `aligned_audio` (our addition, off in the paper config) motion position i also gets
a projection of the music under token slot i (`audio_slots`: MATE's audio sequence
averaged over each slot's frames). Position i predicts the token of slot i, so the music
it has to move to arrives where it is needed instead of being found by attention among
480 frames, which an hour of paired music does not teach. The projection starts at zero.
With `beat_features` the slot also carries the beat phase and interval of its music
(`beat_slots`, appended to the slot's MATE average), through its own zero-started projection.

Two more additions, each a config option that old bundles lack and so load without:
`retrieval` appends the tokens of the nearest training clips (conditions/retrieval.py) to
the condition, each embedded with the motion vocabulary plus its own position and rank;
`audio_prompt` lets a music segment carry a prompt, whose MATE text vector is added to
glob' (scaled by a weight the caller chooses; the projection starts at zero).

Sampling keeps a KV-cache: the condition and any given prefix are run once, then one
token per step. The same masks drive the uncached path, which recomputes everything
each step and draws the same tokens from the same generator. `condition_cache` +
`sample_after` split the condition's part off, so that the audio window can compute it
for a batch of windows ahead of their sampling.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import UTTConfig


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: UTTConfig):
        super().__init__()
        self.heads, self.dropout = cfg.heads, cfg.dropout
        self.c_attn = nn.Linear(cfg.width, 3 * cfg.width)
        self.c_proj = nn.Linear(cfg.width, cfg.width)
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x, mask, cache=None):
        """x (B, S, d); mask (B, 1, S, S_past + S) True = may attend; cache: (k, v) of the
        earlier positions or None. Returns (output, (k, v) including these positions)."""
        b, s, d = x.shape
        q, k, v = self.c_attn(x).split(d, dim=2)
        q, k, v = (t.view(b, s, self.heads, d // self.heads).transpose(1, 2) for t in (q, k, v))
        if cache is not None:
            k, v = torch.cat([cache[0], k], dim=2), torch.cat([cache[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(b, s, d)
        return self.resid_drop(self.c_proj(y)), (k, v)

    def kv(self, x):
        """(k, v) alone, for positions whose outputs nobody reads."""
        b, s, d = x.shape
        _, k, v = self.c_attn(x).split(d, dim=2)  # the same product as forward, bit for bit
        return tuple(t.view(b, s, self.heads, d // self.heads).transpose(1, 2) for t in (k, v))


class MLP(nn.Module):
    def __init__(self, cfg: UTTConfig):
        super().__init__()
        self.c_fc = nn.Linear(cfg.width, cfg.mlp_ratio * cfg.width)
        self.c_proj = nn.Linear(cfg.mlp_ratio * cfg.width, cfg.width)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x):
        return self.drop(self.c_proj(F.gelu(self.c_fc(x))))


class Block(nn.Module):
    def __init__(self, cfg: UTTConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.width)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.width)
        self.mlp = MLP(cfg)

    def forward(self, x, mask, cache=None):
        a, cache = self.attn(self.ln_1(x), mask, cache)
        x = x + a
        return x + self.mlp(self.ln_2(x)), cache


def attention_mask(cond_mask: torch.Tensor, num_motion: int) -> torch.Tensor:
    """(B, C) valid condition positions -> (B, 1, C+M, C+M) boolean mask, True = attend."""
    b, c = cond_mask.shape
    s = c + num_motion
    allowed = torch.ones(s, s, dtype=torch.bool, device=cond_mask.device).tril()
    allowed[:c, :c] = True
    keys = torch.cat([cond_mask, cond_mask.new_ones(b, num_motion)], dim=1)
    return allowed[None, None] & keys[:, None, None, :]


def audio_slots(seq: torch.Tensor, per_token: int, beats: torch.Tensor | None = None) -> torch.Tensor:
    """MATE's audio sequence (B, L, d) -> (B, L // per_token, d), each motion token's frames
    averaged; with `beats` (beat_slots of the same frames) those columns appended."""
    b, length, d = seq.shape
    n = length // per_token
    out = seq[:, :n * per_token].reshape(b, n, per_token, d).mean(dim=2)
    return out if beats is None else torch.cat([out, beats[:, :n].to(out)], dim=-1)


BEAT_DIMS = 4  # sin and cos of the beat phase, a beat in the slot, the beat interval


def beat_slots(beat_column: torch.Tensor, per_token: int) -> torch.Tensor:
    """(B, L) beat one-hot of the audio frames -> (B, L // per_token, BEAT_DIMS): the beat
    phase at each slot's first frame as sin and cos, 1 where a beat falls in the slot, and
    the local beat interval (seconds at 60 fps, minus 0.5). Before the first beat and after
    the last the median interval carries the phase on; no beat at all gives zeros."""
    b, length = beat_column.shape
    n = length // per_token
    out = beat_column.new_zeros(b, n, BEAT_DIMS, dtype=torch.float32)
    starts = torch.arange(n, device=beat_column.device) * per_token
    for i in range(b):
        beats = torch.nonzero(beat_column[i, :n * per_token] > 0.5).flatten().float()
        if len(beats) < 2:
            continue
        gaps = beats.diff()
        period = gaps.median()
        # beat times extended by one median period each side, so every slot has a bracket
        ext = torch.cat([beats[:1] - period * torch.arange(64, 0, -1, device=beats.device), beats,
                         beats[-1:] + period * torch.arange(1, 65, device=beats.device)])
        t = starts.float()
        j = torch.searchsorted(ext, t, right=True).clamp(1, len(ext) - 1) - 1
        interval = ext[j + 1] - ext[j]
        phase = (t - ext[j]) / interval
        out[i, :, 0] = torch.sin(2 * torch.pi * phase)
        out[i, :, 1] = torch.cos(2 * torch.pi * phase)
        out[i, :, 2] = beat_column[i, :n * per_token].reshape(n, per_token).amax(1).float()
        out[i, :, 3] = interval / 60.0 - 0.5
    return out


def filter_logits(logits: torch.Tensor, top_k: int | None = None, top_p: float | None = None) -> torch.Tensor:
    """Keep the top_k largest logits and/or the smallest set whose probability reaches top_p."""
    if top_k is not None and top_k < logits.shape[-1]:
        kth = torch.topk(logits, max(int(top_k), 1), dim=-1).values[..., -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    if top_p is not None and top_p < 1.0:
        sorted_logits, order = torch.sort(logits, dim=-1, descending=True)
        probs = sorted_logits.softmax(-1)
        drop = probs.cumsum(-1) - probs > top_p  # mass before a token already reaches top_p
        sorted_logits = sorted_logits.masked_fill(drop, float("-inf"))
        logits = torch.empty_like(logits).scatter_(-1, order, sorted_logits)
    return logits


def sample_logits(logits: torch.Tensor, temperature: float = 1.0, top_k: int | None = None,
                  top_p: float | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, K) logits -> (B,) token ids. temperature 0 is greedy. Inverse-CDF sampling with
    one uniform per row, so the draw depends on the generator's state only."""
    if temperature <= 0:
        return logits.argmax(-1)
    probs = filter_logits(logits.float() / temperature, top_k, top_p).softmax(-1)
    cdf = probs.cumsum(-1)
    u = torch.rand(probs.shape[0], 1, generator=generator, device=probs.device) * cdf[:, -1:]
    return torch.searchsorted(cdf, u, right=True).squeeze(1).clamp_max(probs.shape[-1] - 1)


class UTT(nn.Module):
    def __init__(self, cfg: UTTConfig, codebook_size: int, cond_dim: int):
        super().__init__()
        d = cfg.width
        self.cfg, self.codebook_size, self.start_id = cfg, codebook_size, codebook_size
        self.tok_emb = nn.Embedding(codebook_size + 1, d)
        self.glob_proj = nn.Linear(cond_dim, d)
        self.noise_proj = nn.Linear(cfg.noise_dim, d)
        self.seq_proj = nn.Linear(cond_dim, d) if cond_dim != d else nn.Identity()
        self.cond_pos = nn.Parameter(torch.zeros(cfg.max_cond_len, d))
        self.motion_pos = nn.Parameter(torch.zeros(cfg.block_size, d))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, codebook_size, bias=False)
        self.slot_proj = nn.Linear(cond_dim, d) if cfg.aligned_audio else None
        self.beat_proj = nn.Linear(BEAT_DIMS, d) if cfg.aligned_audio and cfg.beat_features else None
        self.prompt_proj = nn.Linear(cond_dim, d) if cfg.audio_prompt else None
        if cfg.retrieval:
            self.ret_pos = nn.Parameter(torch.zeros(cfg.retrieval_tokens, d))
            self.ret_rank = nn.Parameter(torch.zeros(cfg.retrieval, d))
        self.apply(self._init_weights)
        for name, p in self.named_parameters():
            if name.endswith("c_proj.weight"):  # GPT-2: residual projections scaled by depth
                nn.init.normal_(p, 0.0, 0.02 / (2 * cfg.layers) ** 0.5)
        nn.init.normal_(self.cond_pos, 0.0, 0.02)
        nn.init.normal_(self.motion_pos, 0.0, 0.02)
        for proj in (self.slot_proj, self.beat_proj, self.prompt_proj):
            if proj is not None:  # a model starts (or is fine-tuned) as if it had none
                nn.init.zeros_(proj.weight)
        if cfg.retrieval:
            nn.init.normal_(self.ret_pos, 0.0, 0.02)
            nn.init.normal_(self.ret_rank, 0.0, 0.02)

    @staticmethod
    def _init_weights(m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, 0.0, 0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    # condition and motion embeddings ---------------------------------------------------
    def draw_noise(self, batch: int, generator=None, device=None) -> torch.Tensor:
        s = self.cfg.noise_scale
        return (torch.rand(batch, self.cfg.noise_dim, generator=generator, device=device) * 2 - 1) * s

    def condition(self, glob, seq, seq_mask, z, retrieved=None, prompt=None, prompt_weight: float = 1.0):
        """-> (condition embeddings (B, C, d), valid mask (B, C)), C = 1 + L (+ k * R).
        retrieved: (tokens (B, k, R), mask (B, k, R)) of retrieved clips or None; prompt:
        (B, cond_dim) MATE text vector of a music segment's prompt or None; prompt_weight: a
        number or (B, 1) per sample (training: 0 for windows without a prompt)."""
        b, length = seq.shape[0], seq.shape[1]
        if 1 + length > self.cfg.max_cond_len:
            raise ValueError(f"condition of {length} steps exceeds the UTT's {self.cfg.max_cond_len - 1}")
        if seq_mask is None:
            seq_mask = torch.ones(b, length, dtype=torch.bool, device=seq.device)
        g = self.glob_proj(glob) + self.noise_proj(z.to(glob))
        if prompt is not None and self.prompt_proj is not None:
            g = g + prompt_weight * self.prompt_proj(prompt.to(glob))
        h = torch.cat([g[:, None], self.seq_proj(seq)], dim=1) + self.cond_pos[: 1 + length]
        mask = torch.cat([seq_mask.new_ones(b, 1), seq_mask.to(torch.bool)], dim=1)
        if retrieved is not None and self.cfg.retrieval:
            tokens, rmask = retrieved
            k, r = tokens.shape[1], min(tokens.shape[2], self.cfg.retrieval_tokens)
            k = min(k, self.cfg.retrieval)
            emb = self.tok_emb(tokens[:, :k, :r]) + self.ret_pos[:r] + self.ret_rank[:k, None]
            h = torch.cat([h, emb.flatten(1, 2)], dim=1)
            mask = torch.cat([mask, rmask[:, :k, :r].flatten(1).to(torch.bool)], dim=1)
        return h, mask

    def _motion(self, ids, offset: int = 0, slots=None):
        """Embeddings of motion positions offset..offset+n; slots (B, S, cond_dim) or None."""
        n = ids.shape[1]
        if offset + n > self.cfg.block_size:
            raise ValueError(f"motion of {offset + n} tokens exceeds the UTT block size {self.cfg.block_size}")
        h = self.tok_emb(ids) + self.motion_pos[offset: offset + n]
        if slots is not None and self.slot_proj is not None:
            part = slots[:, offset: offset + n]
            d = self.slot_proj.in_features
            s = self.slot_proj(part[..., :d])
            if self.beat_proj is not None and part.shape[-1] > d:
                s = s + self.beat_proj(part[..., d:])
            h = torch.cat([h[:, :s.shape[1]] + s, h[:, s.shape[1]:]], dim=1)
        return h

    def _check_tokens(self, tokens, what="tokens"):
        if tokens.dim() != 2:
            raise ValueError(f"{what} must be (B, N), got {tuple(tokens.shape)}")
        if tokens.numel() and (int(tokens.min()) < 0 or int(tokens.max()) >= self.codebook_size):
            raise ValueError(f"{what} out of range 0..{self.codebook_size - 1}")

    def _start(self, b, device):
        return torch.full((b, 1), self.start_id, dtype=torch.long, device=device)

    def _run(self, h, mask, caches=None):
        h = self.drop(h)
        new = []
        for i, block in enumerate(self.blocks):
            h, c = block(h, mask, None if caches is None else caches[i])
            new.append(c)
        return self.ln_f(h), new

    def _hidden(self, cond, cond_mask, ids, slots=None):
        """Motion-position hidden states for [cond, ids] without a cache."""
        h = torch.cat([cond, self._motion(ids, 0, slots)], dim=1)
        out, caches = self._run(h, attention_mask(cond_mask, ids.shape[1]))
        return out[:, cond.shape[1]:], caches

    def _default_z(self, glob, z):
        if z is not None:
            return z
        # like dropout: random in training, off for deterministic evaluation
        return self.draw_noise(glob.shape[0], device=glob.device) if self.training \
            else glob.new_zeros(glob.shape[0], self.cfg.noise_dim)

    # teacher forcing ---------------------------------------------------------------------
    def forward(self, glob, seq, seq_mask, tokens, z=None, slots=None, retrieved=None, prompt=None,
                prompt_weight=1.0, history=None):
        """Logits (B, N, K): logit i predicts token i from the start token and tokens < i.
        z=None draws noise in training mode and uses z = 0 in eval mode; slots: audio_slots
        of a music condition (None for text); retrieved, prompt: as `condition`; history:
        the tokens fed in place of `tokens` (training corrupts them), None: `tokens`."""
        self._check_tokens(tokens)
        history = tokens if history is None else history
        self._check_tokens(history, "history")
        if tokens.shape[1] == 0:
            raise ValueError("teacher forcing needs at least one target token")
        cond, cond_mask = self.condition(glob, seq, seq_mask, self._default_z(glob, z), retrieved, prompt,
                                         prompt_weight)
        ids = torch.cat([self._start(history.shape[0], history.device), history[:, :-1]], dim=1)
        h, _ = self._hidden(cond, cond_mask, ids, slots)
        return self.head(h)

    def forward_after(self, caches, cond_mask, tokens, slots=None):
        """The logits `forward` gives for `tokens`, from the condition's `condition_cache`
        (with gradients): one condition serves many token sequences, as the beat reward's
        draws of one window (a condition is ten times longer than its motion)."""
        self._check_tokens(tokens)
        ids = torch.cat([self._start(tokens.shape[0], tokens.device), tokens[:, :-1]], dim=1)
        n = ids.shape[1]
        h, _ = self._run(self._motion(ids, 0, slots), attention_mask(cond_mask, n)[:, :, -n:], caches)
        return self.head(h)

    def condition_cache(self, glob, seq, seq_mask, z, **cond_kw):
        """(per-block (k, v) of the condition, its mask (B, 1+L)). The condition never
        attends to motion, so this serves whatever tokens follow: the audio window
        computes it for many windows in one batch, ahead of their sampling steps."""
        cond, cond_mask = self.condition(glob, seq, seq_mask, z, **cond_kw)
        h, keys, caches = self.drop(cond), cond_mask[:, None, None, :], []
        for block in self.blocks[:-1]:
            h, c = block(h, keys)
            caches.append(c)
        caches.append(self.blocks[-1].attn.kv(self.blocks[-1].ln_1(h)))  # last block: keys only
        return caches, cond_mask

    # sampling ----------------------------------------------------------------------------
    def _check_prefix(self, prefix, b, device, num_tokens):
        if prefix is None:
            prefix = torch.zeros(b, 0, dtype=torch.long, device=device)
        prefix = prefix.to(device=device, dtype=torch.long)
        self._check_tokens(prefix, "prefix")
        if prefix.shape[0] != b:
            raise ValueError(f"prefix batch {prefix.shape[0]} does not match condition batch {b}")
        total = prefix.shape[1] + num_tokens
        if num_tokens < 0 or total > self.cfg.block_size:
            raise ValueError(f"cannot sample {num_tokens} tokens after {prefix.shape[1]}: "
                           f"the UTT holds at most {self.cfg.block_size}")
        return prefix

    def _draw(self, h, caches, cond_mask, ids, num_tokens, pick, slots):
        """The KV-cached steps after a prefill that left hidden states h for ids."""
        b, out = ids.shape[0], [ids]
        for i in range(num_tokens):
            nxt = pick(self.head(h[:, -1]))[:, None]
            out.append(nxt)
            if i == num_tokens - 1:
                break
            pos = ids.shape[1] + i  # motion position of the token just drawn
            keys = torch.cat([cond_mask, cond_mask.new_ones(b, pos + 1)], dim=1)
            h, caches = self._run(self._motion(nxt, pos, slots), keys[:, None, None, :], caches)
        return torch.cat(out, dim=1)[:, 1:]

    @torch.no_grad()
    def sample(self, glob, seq, seq_mask, num_tokens: int, prefix=None, temperature: float = 1.0,
               top_k: int | None = None, top_p: float | None = None, generator=None, z=None,
               use_cache: bool = True, slots=None, **cond_kw) -> torch.Tensor:
        """Tokens (B, P + num_tokens): the prefix (B, P), kept as given, then new tokens.
        z=None draws z ~ U(-noise_scale, noise_scale) from `generator` (the demo's recipe);
        pass zeros for the deterministic variant. cond_kw: retrieved, prompt, prompt_weight
        as `condition`."""
        b, device = glob.shape[0], glob.device
        prefix = self._check_prefix(prefix, b, device, num_tokens)
        if num_tokens == 0:
            return prefix
        was_training = self.training
        self.eval()
        try:
            if z is None:
                z = self.draw_noise(b, generator, device)
            cond, cond_mask = self.condition(glob, seq, seq_mask, z, **cond_kw)
            ids = torch.cat([self._start(b, device), prefix], dim=1)
            pick = lambda logits: sample_logits(logits, temperature, top_k, top_p, generator)  # noqa: E731
            if not use_cache:
                for _ in range(num_tokens):
                    h, _ = self._hidden(cond, cond_mask, ids, slots)
                    ids = torch.cat([ids, pick(self.head(h[:, -1]))[:, None]], dim=1)
                return ids[:, 1:]
            h, caches = self._hidden(cond, cond_mask, ids, slots)  # prefill condition + start + prefix
            return self._draw(h, caches, cond_mask, ids, num_tokens, pick, slots)
        finally:
            self.train(was_training)

    @torch.no_grad()
    def sample_after(self, caches, cond_mask, num_tokens: int, prefix=None, temperature: float = 1.0,
                     top_k: int | None = None, top_p: float | None = None, generator=None,
                     slots=None) -> torch.Tensor:
        """What `sample` draws for the same condition, prefix and generator, from the
        condition's `condition_cache` instead of the condition itself."""
        if self.training:
            raise RuntimeError("sample_after needs the UTT in eval mode")
        b, device = cond_mask.shape[0], cond_mask.device
        prefix = self._check_prefix(prefix, b, device, num_tokens)
        if num_tokens == 0:
            return prefix
        ids = torch.cat([self._start(b, device), prefix], dim=1)
        n = ids.shape[1]
        h, caches = self._run(self._motion(ids, 0, slots), attention_mask(cond_mask, n)[:, :, -n:], caches)
        pick = lambda logits: sample_logits(logits, temperature, top_k, top_p, generator)  # noqa: E731
        return self._draw(h, caches, cond_mask, ids, num_tokens, pick, slots)
