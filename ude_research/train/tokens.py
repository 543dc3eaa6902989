"""VQ tokens of every training window, computed once and cached beside the bundle."""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from ude_core.errors import UDEError, atomic_output
from ude_research.data.dataset import draw_clips
from ude_research.train.run import say


@dataclass
class Tokens:
    table: np.ndarray   # (M, 4): clip index, first frame, offset into tokens, token count
    tokens: np.ndarray  # flat token ids
    by_clip: dict       # clip index -> row indices of its windows

    def rows(self, clip_index: int) -> np.ndarray:
        return self.by_clip.get(clip_index, np.zeros(0, np.int64))


def token_windows(ds, window: int, stride_frames: int) -> list[tuple[int, int, int]]:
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


def window_frames(ds, clip, start: int, n: int) -> np.ndarray:
    from ude_research.data.dataset import face_forward

    raw = np.asarray(ds.motion[clip.start + start:clip.start + start + n])
    return ds.normalise_motion(face_forward(raw, ds.frame_repr)).astype(np.float32)


def load_tokens(run, vq_key: str) -> Tokens:
    """Tokenise every window with the bundle's VQ once; reuse the cache while dataset and VQ stay."""
    import torch

    from ude_core.models.bundle import load_bundle

    path = run.out / "train" / "tokens.npz"
    stride = max(1, run.opts.token_stride)
    key = f"{run.data_key}:{vq_key}:{run.cfg.window_frames}:{stride}"
    fresh = not path.is_file()
    if not fresh:
        with np.load(path, allow_pickle=False) as z:
            fresh = str(z["key"]) != key
    if fresh and run.dist.main:
        say(run, "tokenising the dataset with the trained VQ")
        vq = load_bundle(run.out, only=("vq",), device=run.dist.device).vq.eval()
        wins = token_windows(run.ds, run.cfg.window_frames, stride * run.cfg.downsample)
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
                x = np.stack([window_frames(run.ds, run.ds.clips[wins[r][0]], wins[r][1], n) for r in part])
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
    return Tokens(table, flat, {k: np.asarray(v) for k, v in by_clip.items()})


def pick_rows(tok: Tokens, clips: list[int], batch: int, rng, p: np.ndarray | None = None) -> list[int]:
    """Clips uniformly (as MotionDataset.sample) or with probabilities p, then one of each
    clip's windows."""
    picks = [clips[i] for i in draw_clips(len(clips), batch, rng, p)]
    return [int(tok.rows(c)[rng.integers(0, len(tok.rows(c)))]) for c in picks]


def token_batch(run, tok: Tokens, rows: list[int]):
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


def corrupt_tokens(tokens, max_rate: float, codebook_size: int, rng):
    """The history fed to the UTT in training (T2M-GPT's corruption): each window's tokens
    replaced by random codes at a rate drawn from [0, max_rate]. Teacher forcing otherwise
    lets the next token follow from the clip's own past, which at generation is the model's
    own and often wrong; a corrupted past makes it lean on the condition."""
    import torch

    rate = rng.random((tokens.shape[0], 1)) * max_rate
    swap = torch.from_numpy(rng.random(tuple(tokens.shape)) < rate).to(tokens.device)
    codes = torch.from_numpy(rng.integers(0, codebook_size, tuple(tokens.shape))).to(tokens)
    return torch.where(swap, codes, tokens)


class TokenData:
    """The cached token windows of the train and val clips, grouped for sampling."""

    def __init__(self, run, vq_key: str):
        cfg, ds = run.cfg, run.ds
        if run.window % cfg.downsample or not cfg.downsample <= run.window <= cfg.window_frames:
            raise UDEError(f"--window for {run.opts.stage} must be a multiple of {cfg.downsample} frames "
                           f"up to {cfg.window_frames}, got {run.window}")
        self.tok = load_tokens(run, vq_key)
        self.clips = {s: [i for i, c in enumerate(ds.clips) if c.split == s and len(self.tok.rows(i))]
                      for s in ("train", "val")}
        has_text = lambda c: any(t.strip() for t in c.texts)  # noqa: E731
        has_audio = lambda c: ds.audio is not None and c.has_audio  # noqa: E731
        self.pools = {(s, m): [i for i in self.clips[s] if (has_text if m == "text" else has_audio)(ds.clips[i])]
                      for s in ("train", "val") for m in ("text", "audio")}
