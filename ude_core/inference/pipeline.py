"""UDEPipeline: segments of text and audio in, SMPL-24 motion out.

    condition --MATE--> global + sequence embedding --UTT--> motion tokens --VQ or DMD--> frames

Segments are chained the way the paper's Fig. 8 does it: every segment after the first
starts its token sampling from the last `PREFIX_TOKENS` tokens of the one before, so one
token sequence runs through the whole job and the transitions are the model's own.

Audio is followed with the authors' sliding window: an 8 s window (480 audio frames)
predicts its first tokens at once, then the window slides one token (12 audio frames)
at a time and each step predicts one more token from the latest window. Token slot s
always sees the audio of slots s-39..s; the slots a prefix occupies before the music
starts hear silence (the mean audio feature), so tokens and music stay aligned.
With `audio_hop` h > 1 (the model's config, or Options) the window slides h tokens at
a time and predicts h tokens from each, as the first window predicts all of its own: h
times fewer MATE encodings, the cost that dominates music. The window then ends at the
last of its h slots, so the earlier ones hear up to h-1 slots of music ahead of them and
as much less of the music behind. Music segments are beat-synced afterwards (beatsync).

Before any token is drawn, `chain.plan_chain` gives each segment its seed (Segment.seed, else
job.segment_seed(Options.seed, index)), its frames and tokens, and for music its range and
beat sync, with the joins between text and music moved onto beats. Each segment draws
from its own seed and each take decodes from its own (job.decode_seed), so `regenerate`
can draw one segment again, decode the previous take again exactly and splice.

Where the model has them (config options of the UTT): a prompt's condition also holds the
tokens of the training clips nearest it (conditions/retrieval.py); a music segment may
carry a prompt, weighted by `Options.prompt_weight`; each token slot of the music hears the
beat phase under it (utt.beat_slots).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..post import beatsync
from ..motion import features as feats
from ..errors import Cancelled, UDEError
from . import rerank
from .chain import SegmentPlan, plan_chain
from .job import Options, Segment, decode_seed
from .provenance import model_info, provenance_record
from .splice import splice
from ..motion.motion import KIND_AUDIO, KIND_TEXT, Motion

PREFIX_TOKENS = 8  # the paper's text-then-audio transition
MODEL_ENV = "UDE_MODEL"
DEFAULT_MODEL_NAME = "ude-default"
ProgressFn = Callable[[str, float], None]
CancelFn = Callable[[], bool]


def default_model_dir() -> Path | None:
    """The shipped model: $UDE_MODEL, else assets/ude-default beside the engine."""
    if os.environ.get(MODEL_ENV):
        return Path(os.environ[MODEL_ENV])
    # <repo>/assets in a checkout, <extension>/assets in Blender: beside ude_core either way
    candidate = Path(__file__).resolve().parents[2] / "assets" / DEFAULT_MODEL_NAME
    return candidate if (candidate / "config.json").is_file() else None


@dataclass
class _Context:
    """Per-call state handed down to the sampling and decoding steps."""

    options: Options
    generator: "object"  # torch.Generator
    progress: ProgressFn
    cancel: CancelFn

    def check(self):
        if self.cancel():
            raise Cancelled("generation cancelled")


def _checked(segments: Sequence[Segment]) -> list[Segment]:
    segments = [s.validate(f"segment {i + 1}") for i, s in enumerate(segments)]
    if not segments:
        raise UDEError("nothing to generate: no segments given")
    return segments


class UDEPipeline:
    def __init__(self, bundle, text_encoder=None, text_weights: str | None = None):
        self.bundle = bundle
        self.config = bundle.config
        self.frame_repr = {75: "ude75", 147: "rot6d"}.get(self.config.frame_dim)
        if self.frame_repr is None:
            raise UDEError(f"model frame size {self.config.frame_dim} matches no known frame layout")
        self._text_encoder = text_encoder
        self._text_weights = text_weights
        # True: recompute as the authors' release does (no KV-cache, every audio window
        # encoded on its own); the same tokens, slower. For `ude bench` and the tests.
        self.recompute = False
        self._last_features = (None, None)  # (file key, features): generating again reuses them
        self._last_probe = (None, None)  # the same for a beat join's look at a music's start
        self._model_info: dict | None = None
        from ..conditions.retrieval import RetrievalIndex

        self.retrieval = RetrievalIndex.from_stats(bundle.stats) if self.config.utt.retrieval else None
        if self.config.utt.retrieval and self.retrieval is None and bundle.has("utt"):
            raise UDEError(f"model {bundle.path} uses retrieval but its stats.safetensors holds no retrieval index")
        for m in bundle.modules.values():
            m.eval()

    @classmethod
    def load(cls, model_dir: str | os.PathLike | None = None, text_weights: str | None = None) -> "UDEPipeline":
        """Load a bundle (default: the shipped model); `text_weights` is a CLIP file if the
        model was trained with CLIP's text tower."""
        from ..models.bundle import load_bundle

        path = Path(model_dir) if model_dir else default_model_dir()
        if path is None:
            raise UDEError("no model given and no built-in model found in assets/ "
                           f"(set --model or {MODEL_ENV}, or make one with `ude init`)")
        from ..models.bundle import INFERENCE_MODULES

        return cls(load_bundle(path, only=INFERENCE_MODULES), text_weights=text_weights)

    # --- front ends -------------------------------------------------------------------
    @property
    def text_encoder(self):
        if self._text_encoder is None:
            from ..conditions.text import load_text_encoder

            self._text_encoder = load_text_encoder(self.config.text_encoder, self._text_weights)
        from ..conditions.text import check_encoder

        check_encoder(self.config.text_encoder, self._text_encoder)
        dim = getattr(self._text_encoder, "dim", 0)
        if dim and dim != self.config.text_dim:  # a config.json that contradicts itself
            raise UDEError(f"model config has text_dim {self.config.text_dim} but its text encoder "
                           f"{self.config.text_encoder} gives {dim} numbers per token")
        return self._text_encoder

    def _stat(self, name: str, dim: int):
        import torch

        value = self.bundle.stats.get(name)
        if value is None:
            return torch.zeros(dim) if name.endswith("mean") else torch.ones(dim)
        return value.float()

    def _encode_text(self, prompt: str, batch: int):
        """MATE's (glob, seq, mask) of the prompt for `batch` samples, and the UTT keywords
        it brings: the retrieved clips' tokens where the model uses retrieval."""
        import torch

        from ..conditions.retrieval import sentence_embedding

        hidden, mask = self.text_encoder.encode([prompt])
        with torch.inference_mode():
            glob, seq, mask = self.bundle.mate(hidden.float(), mask, "text")
        kw = {}
        if self.retrieval is not None:
            entries = self.retrieval.nearest(sentence_embedding(hidden.float(), mask), self.config.utt.retrieval,
                                             distinct=self.config.utt.retrieval_distinct)
            tokens, rmask = self.retrieval.gather(entries)
            kw["retrieved"] = (tokens.expand(batch, -1, -1), rmask.expand(batch, -1, -1))
        return glob.expand(batch, -1), seq.expand(batch, -1, -1), mask.expand(batch, -1), kw

    def _raw_audio_features(self, seg: Segment, refuse_silence: bool = True) -> np.ndarray:
        """(N, 438) features of the segment's range of its music, 60 fps, before normalisation;
        refuse_silence=False for the few seconds a beat join looks at (chain.py)."""
        from ..conditions.audio import features_from_file

        try:  # the same range of the same, unchanged file: its features are already known
            st = os.stat(seg.path)
            key = (os.path.realpath(seg.path), st.st_mtime_ns, st.st_size, seg.start, seg.end)
        except OSError:
            key = None
        slot = "_last_features" if refuse_silence else "_last_probe"
        last_key, last = getattr(self, slot)
        if key is not None and last_key == key:
            return last
        raw = features_from_file(seg.path, seg.start, seg.end, refuse_silence=refuse_silence)
        setattr(self, slot, (key, raw))
        return raw

    def _normalise_audio(self, raw: np.ndarray):
        import torch

        mean = self._stat("audio_mean", raw.shape[1])
        std = self._stat("audio_std", raw.shape[1])
        return (torch.from_numpy(np.ascontiguousarray(raw, dtype=np.float32)) - mean) / std

    # --- token sampling ---------------------------------------------------------------
    def _sample_kw(self, ctx: _Context) -> dict:
        o = ctx.options
        top_k = self.config.top_k if o.top_k is None else o.top_k
        return dict(temperature=o.temperature, top_k=top_k or None, top_p=o.top_p, generator=ctx.generator)

    def _drafts(self, o: Options) -> int:
        """Drafts per take: the options', else the model's; one without retrieval (nothing to compare with)."""
        return (self.config.drafts if o.drafts is None else o.drafts) if self.retrieval is not None else 1

    def _music_drafts(self, o: Options) -> int:
        """Music drafts per take: the options', else the model's without beat sync and one
        with it (the sync puts any draft on the beats: more would add only time)."""
        if o.music_drafts is not None:
            return o.music_drafts
        return 1 if o.beat_sync else self.config.music_drafts

    def _text_tokens(self, seg: Segment, n: int, prefix, ctx: _Context, batch: int):
        """n tokens for a text segment, each take the best of the options' drafts (rerank.py)
        where the model retrieves clips."""
        drafts = self._drafts(ctx.options)
        if drafts <= 1:
            return self._draw_text(seg, n, prefix, ctx, batch)[0]
        rows = None if prefix is None else prefix.repeat_interleave(drafts, dim=0)
        tokens, retrieved = self._draw_text(seg, n, rows, ctx, batch * drafts)
        ctx.progress("choosing among drafts", 0.0)
        window = tokens[:, :self.config.window_tokens]
        described = np.stack([rerank.describe(m.joints(), self.config.fps) for m in self._vq_motions(window)])
        ref_tokens, ref_mask = (t[0] for t in retrieved)
        refs = [rerank.describe(m.joints(), self.config.fps) for t, keep in zip(ref_tokens, ref_mask)
                if keep.sum() >= 2 for m in self._vq_motions(t[keep][None])]
        best = [take * drafts + rerank.pick(described[take * drafts:(take + 1) * drafts], np.array(refs))
                for take in range(batch)]
        return tokens[best]

    def _vq_motions(self, tokens) -> list[Motion]:
        """Tokens (B, N) -> the VQ decoder's motion, one per row (one window: drafts and
        retrieved clips are compared over at most 8 s)."""
        import torch

        with torch.inference_mode():
            return self._motions(self.bundle.vq.decode(tokens))

    def _motions(self, frames) -> list[Motion]:
        """Normalised frames (B, T, D) -> one Motion per row."""
        mean = self._stat("motion_mean", self.config.frame_dim)
        std = self._stat("motion_std", self.config.frame_dim)
        return [feats.decode(f, self.frame_repr, fps=self.config.fps) for f in (frames * std + mean).numpy()]

    def _draw_text(self, seg: Segment, n: int, prefix, ctx: _Context, batch: int):
        """n tokens (batch, n) for a text segment and the retrieved clips' (tokens, mask)
        (None without retrieval); beyond the UTT's block, slide with half a block of context."""
        import torch

        utt = self.bundle.utt
        glob, seq, mask, cond_kw = self._encode_text(seg.prompt, batch)
        z = utt.draw_noise(batch, ctx.generator)
        block, context = utt.cfg.block_size, utt.cfg.block_size // 2
        tail = torch.zeros(batch, 0, dtype=torch.long) if prefix is None else prefix
        new, done = [], 0
        while done < n:
            ctx.check()
            ctx.progress("sampling tokens", done / n)
            step = min(n - done, block - tail.shape[1])
            with torch.inference_mode():
                out = utt.sample(glob, seq, mask, step, prefix=tail, z=z, use_cache=not self.recompute,
                                 **self._sample_kw(ctx), **cond_kw)
            new.append(out[:, tail.shape[1]:])
            done += step
            tail = out[:, -context:]
        return torch.cat(new, dim=1), cond_kw.get("retrieved")

    def _music_tokens(self, seg: Segment, raw: np.ndarray, prefix, ctx: _Context, batch: int):
        """The tokens of a music segment, each take the best of the options' music drafts:
        the draft whose motion (VQ-decoded) keeps the music's beat best beyond chance
        (beats.beat_gain), so that the network's own timing, not the beat sync, puts it there."""
        import torch

        from ..conditions.audio import music_beats
        from ..motion.beats import beat_gain

        o = ctx.options
        drafts = self._music_drafts(o)
        if drafts <= 1:
            return self._audio_tokens(seg, raw, prefix, ctx, batch)
        rows = None if prefix is None else prefix.repeat_interleave(drafts, dim=0)
        tokens = self._audio_tokens(seg, raw, rows, ctx, batch * drafts, share=drafts)
        ctx.progress("choosing among drafts", 0.0)
        heard = None
        if self.config.vq.beat_dims:
            heard = torch.from_numpy(self._segment_beats(raw, tokens.shape[1]))[None]
        with torch.inference_mode():  # the VQ judges, as for text drafts: the DMD would diffuse every draft
            motions = self._motions(self._decode(tokens, replace(ctx, options=replace(o, decoder="vq")), heard))
        rng = np.random.default_rng(0)  # the same chance for every draft: the choice is the music's
        beats = music_beats(raw)
        gains = [beat_gain(m.joints(), m.fps, beats, rng) for m in motions]
        gains = np.array([-np.inf if g is None else g for g in gains]).reshape(batch, drafts)
        return tokens[np.arange(batch) * drafts + gains.argmax(1)]

    def _audio_tokens(self, seg: Segment, raw: np.ndarray, prefix, ctx: _Context, batch: int, share: int = 1):
        """The authors' sliding window over raw features (N, 438), see the module docstring.
        Each `share` rows in turn (a take's music drafts) share their noise, so the condition's
        keys, the most of a music window's cost, are computed once for them."""
        import torch

        from ..conditions.audio import BEAT_COLUMN
        from ..models.utt import audio_slots, beat_slots

        cfg, utt, mate = self.config, self.bundle.utt, self.bundle.mate
        if raw.shape[1] != cfg.audio_dim:  # a config.json made for other music features
            raise UDEError(f"model config has audio_dim {cfg.audio_dim} but the music features "
                           f"have {raw.shape[1]} numbers per frame")
        per, win = cfg.audio_per_token, cfg.window_tokens
        audio = self._normalise_audio(raw)
        n = audio.shape[0] // per
        if n < 1:
            raise UDEError(f"{seg.path}: audio range is shorter than one motion token "
                           f"({per / cfg.audio_fps:.2f} s)")
        p = 0 if prefix is None else prefix.shape[1]
        audio = torch.cat([audio.new_zeros(p * per, audio.shape[1]), audio[: n * per]])
        slots = p + n
        # the beat phase of the whole segment, so that a window's edges know the beats beyond it
        beats = None
        if utt.cfg.beat_features:
            column = torch.from_numpy(np.ascontiguousarray(raw[: n * per, BEAT_COLUMN], dtype=np.float32))
            beats = beat_slots(torch.cat([column.new_zeros(p * per), column])[None], per)
        takes = batch // share
        z = utt.draw_noise(takes, ctx.generator).repeat_interleave(share, dim=0)
        kw = self._sample_kw(ctx)
        cond_kw = self._audio_prompt(seg, batch, ctx.options.prompt_weight)
        kw.update(cond_kw)

        def music_slots(seq, first_slot: int):
            part = None if beats is None else beats[:, first_slot:first_slot + seq.shape[1] // per]
            return audio_slots(seq, per, part)

        def encode(first_slot: int, count: int):
            """The window's condition, and the sampling keywords with its music per slot."""
            window = audio[first_slot * per:(first_slot + count) * per][None]
            glob, seq, mask = mate(window, None, "audio")
            cond = glob.expand(batch, -1), seq.expand(batch, -1, -1), mask.expand(batch, -1)
            return cond, dict(kw, slots=music_slots(seq, first_slot).expand(batch, -1, -1))

        with torch.inference_mode():
            first = min(win, slots)
            cond, skw = encode(0, first)
            if share > 1 and not self.recompute:
                keys, cond_mask = utt.condition_cache(*(t[:takes] for t in cond), z[::share],
                                                      **self._rows(cond_kw, takes, 1))
                tokens = utt.sample_after(self._shared(keys, share), cond_mask.repeat_interleave(share, dim=0),
                                          first - p, prefix=prefix, slots=skw["slots"], **self._sample_kw(ctx))
            else:
                tokens = utt.sample(*cond, first - p, prefix=prefix, z=z, use_cache=not self.recompute, **skw)
            hop = ctx.options.audio_hop or cfg.audio_hop
            # After the first window, each window samples its last `hop` slots after the
            # tokens already inside it, the way the first window samples all of its own.
            # Hop 1 is the authors' window, step for step.
            steps = [(s, min(hop, slots - s)) for s in range(first, slots, hop)]
            if self.recompute:
                for s, h in steps:
                    ctx.check()
                    ctx.progress("sampling tokens", (s - p) / n)
                    cond, skw = encode(s + h - win, win)
                    out = utt.sample(*cond, h, prefix=tokens[:, -(win - h):], z=z, use_cache=False, **skw)
                    tokens = torch.cat([tokens, out[:, win - h:]], dim=1)
                return tokens[:, p:]
            # The same steps, fast: a window's condition does not depend on the tokens, so
            # MATE and the UTT's condition keys run for a batch of windows at once and each
            # window then runs only its motion positions. Batches stay ~64 MB (10 minutes of
            # music need no more memory than 30 s).
            d = utt.cfg.width
            chunk = max(1, (64 << 20) // (4 * 2 * len(utt.blocks) * batch * (1 + win * per) * d))
            for c0 in range(0, len(steps), chunk):
                part = steps[c0:c0 + chunk]
                windows = torch.stack([audio[(s + h - win) * per:(s + h) * per] for s, h in part])
                glob, seq, mask = mate(windows, None, "audio")
                rep = lambda t: t.repeat_interleave(takes, dim=0)  # noqa: E731  window-major, then takes
                caches, cond_mask = utt.condition_cache(rep(glob), rep(seq), rep(mask), z[::share].repeat(len(part), 1),
                                                        **self._rows(cond_kw, takes, len(part)))
                caches, cond_mask = self._shared(caches, share), cond_mask.repeat_interleave(share, dim=0)
                music = torch.cat([music_slots(seq[j:j + 1], s + h - win) for j, (s, h) in enumerate(part)])
                music = music.repeat_interleave(batch, dim=0)
                for j, (s, h) in enumerate(part):
                    ctx.check()
                    ctx.progress("sampling tokens", (s - p) / n)
                    rows = slice(j * batch, (j + 1) * batch)
                    out = utt.sample_after([(k[rows], v[rows]) for k, v in caches], cond_mask[rows], h,
                                           prefix=tokens[:, -(win - h):], slots=music[rows],
                                           **self._sample_kw(ctx))
                    tokens = torch.cat([tokens, out[:, win - h:]], dim=1)
        return tokens[:, p:]

    @staticmethod
    def _rows(cond_kw: dict, rows: int, windows: int) -> dict:
        """A music prompt's keywords (every row alike) for `rows` rows, for each of `windows` windows."""
        return {k: (v[:rows].repeat(windows, 1) if k == "prompt" else
                    tuple(t[:rows].repeat(windows, 1, 1) for t in v) if k == "retrieved" else v)
                for k, v in cond_kw.items()}

    @staticmethod
    def _shared(caches, share: int):
        """Condition keys of each row for the `share` rows that follow it."""
        return caches if share == 1 else [tuple(t.repeat_interleave(share, dim=0) for t in c) for c in caches]

    def _audio_prompt(self, seg: Segment, batch: int, weight: float) -> dict:
        """UTT keywords for a music segment's prompt: its MATE text vector and retrieval."""
        if not seg.prompt.strip() or weight == 0:
            return {}
        if not self.config.utt.audio_prompt:
            raise UDEError("this model cannot take a prompt on a music segment (it was trained "
                           "without utt.audio_prompt); leave the music segment's prompt empty")
        glob, _, _, kw = self._encode_text(seg.prompt, batch)
        return dict(kw, prompt=glob, prompt_weight=weight)

    # --- decoding -----------------------------------------------------------------------
    def _decode(self, tokens, ctx: _Context, beats=None):
        """Tokens (B, N) -> normalised frames (B, 4N, D), window by window with cross-fades,
        because both decoders were trained on 8 s windows; `beats` (1, 4N, beat_dims) for
        a decoder that hears them (_decoder_beats)."""
        import torch

        win = self.config.window_tokens
        overlap = PREFIX_TOKENS
        n = tokens.shape[1]
        starts = [0] if n <= win else list(range(0, n - win, win - overlap)) + [n - win]
        d = self.config.downsample
        out = None
        weight = torch.zeros(n * d)
        for i, s in enumerate(starts):
            ctx.check()
            ctx.progress("decoding", i / len(starts))
            part = None if beats is None else beats[:, s * d:(s + win) * d].expand(tokens.shape[0], -1, -1)
            piece = self._decode_window(tokens[:, s:s + win], ctx, part)
            ramp = torch.ones(piece.shape[1])
            fade = overlap * d
            if s > 0:
                ramp[:fade] = torch.linspace(0, 1, fade + 2)[1:-1]
            if s + win < n:
                ramp[-fade:] = torch.linspace(1, 0, fade + 2)[1:-1]
            if out is None:
                out = piece.new_zeros(piece.shape[0], n * d, piece.shape[2])
            out[:, s * d:s * d + piece.shape[1]] += piece * ramp[None, :, None]
            weight[s * d:s * d + piece.shape[1]] += ramp
        return out / weight[None, :, None]

    def _decode_window(self, tokens, ctx: _Context, beats=None):
        import torch

        o = ctx.options
        with torch.inference_mode():
            if o.decoder == "vq":
                return self.bundle.vq.decode(tokens, beats)
            dmd, diffusion = self.bundle.dmd, self.bundle.diffusion()
            shape = (tokens.shape[0], tokens.shape[1] * self.config.downsample, self.config.frame_dim)
            common = dict(generator=ctx.generator, cancel=ctx.cancel)
            if self.config.dmd.vq_root:
                root = torch.zeros(self.config.frame_dim, dtype=torch.bool)
                root[:feats.ROOT_CHANNELS] = True
                common["known"] = (self.bundle.vq.decode(tokens, beats), root)
            # no steps asked for: the model's own sampler; all steps asked for: full DDPM
            steps = o.steps or self.config.dmd.sample_steps
            if steps >= diffusion.num_steps or (o.steps is None and self.config.dmd.sampler == "ddpm"):
                return diffusion.ddpm_sample(dmd.denoiser(tokens), shape, **common)
            return diffusion.ddim_sample(dmd.denoiser(tokens), shape, steps=steps, **common)

    def _decoder_beats(self, plans: Sequence[SegmentPlan]):
        """(1, frames, beat_dims) for a VQ decoder that hears the beats, else None: on a
        music segment the beats of the music its tokens were drawn to (stretched as the
        UTT heard it, so they sit on the token frames), zeros on a text segment."""
        import torch

        dims, d = self.config.vq.beat_dims, self.config.downsample
        if not dims:
            return None
        parts = [np.zeros((p.tokens * d, dims), np.float32) if p.raw is None else self._segment_beats(p.raw, p.tokens)
                 for p in plans]
        return torch.from_numpy(np.concatenate(parts))[None]

    def _segment_beats(self, raw: np.ndarray, tokens: int) -> np.ndarray:
        """(frames, beat_dims) beat features (vq.frame_beats) of one music segment's
        `tokens` tokens, from its music features."""
        from ..conditions.audio import music_beats
        from ..models.vq import frame_beats

        per_frame = self.config.audio_fps / self.config.fps
        return frame_beats(music_beats(raw) / per_frame, tokens * self.config.downsample)

    # --- the whole job ------------------------------------------------------------------
    def generate(self, segments: Sequence[Segment], options: Options | None = None,
                 progress: ProgressFn | None = None, cancel: CancelFn | None = None) -> list[Motion]:
        """One Motion per sample (options.samples), with tokens, segments, texts and
        provenance filled in. Segment i draws from its own seed (Segment.seed, else
        job.segment_seed(options.seed, i))."""
        options = (options or Options()).validate()
        segments = _checked(segments)
        ctx = self._context(options, progress, cancel)
        plans = self._plan(segments, options)
        tokens = self._sample_chain(plans, 0, None, ctx, options.samples)
        motions = []
        for take in range(options.samples):
            m = self._render(tokens[take], plans, ctx, take)
            m.provenance = self._provenance(plans, options, take)
            motions.append(m)
        return motions

    def regenerate(self, previous_tokens, segments: Sequence[Segment], index: int, options: Options,
                   seed: int | None = None, progress: ProgressFn | None = None, cancel: CancelFn | None = None,
                   *, previous_segments: Sequence[Segment] | None = None, take: int = 0,
                   previous_motion: Motion | None = None) -> Motion:
        """Segment `index` (from 0) of a take drawn again, with `seed` (None: its own).

        `previous_tokens` are the take's `motion.tokens`, made by `generate` (or an earlier
        regenerate) from `previous_segments` (default: `segments`) with `options`; `take` is
        which of its samples it was. The segments before `index` keep their tokens and their
        frames bit for bit; segment `index` (as `segments` now asks for it) starts from their
        last PREFIX_TOKENS tokens and the segments after it follow with their own seeds.

        The kept frames are `previous_motion`'s where it is given (the take itself, e.g. its
        .npz); else the previous tokens are decoded again, which gives generate's frames
        exactly, but not those of a take that was itself regenerated (its frames after its
        own join were spliced on, see splice.py): pass that one's motion."""
        import torch

        options = options.validate()
        segments = list(_checked(segments))
        previous = segments if previous_segments is None else list(_checked(previous_segments))
        if not (isinstance(index, int) and 0 <= index < len(segments)):
            raise UDEError(f"no segment {index} to regenerate: the chain has segments 0 to {len(segments) - 1}")
        if index > len(previous):
            raise UDEError(f"segment {index} follows segments the previous motion does not have "
                           f"(it had {len(previous)})")
        if seed is not None:
            segments[index] = replace(segments[index].validate(), seed=seed).validate(f"segment {index + 1}")
        if not 0 <= take < options.samples:
            raise UDEError(f"take {take} is not one of the {options.samples} samples")
        tokens = self._checked_tokens(previous_tokens)
        ctx = self._context(options, progress, cancel)
        old_plans = self._plan(previous, options)
        if sum(p.tokens for p in old_plans) != len(tokens):
            raise UDEError(f"the previous motion has {len(tokens)} tokens but its segments and options "
                           f"make {sum(p.tokens for p in old_plans)}: it was made from other segments or options")
        plans = self._plan(segments, options, fixed=old_plans[:index])
        kept = sum(p.tokens for p in plans[:index])
        prefix = None
        if index:  # the last tokens of the segment before, as generate chained them
            prefix = torch.as_tensor(tokens[kept - plans[index - 1].tokens:kept][-PREFIX_TOKENS:])[None]
        new = self._sample_chain(plans[index:], index, prefix, ctx, 1)[0]
        chain = np.concatenate([tokens[:kept], new.numpy()])
        motion = self._render(chain, plans, ctx, take)
        boundary = sum(p.frames for p in plans[:index])
        if boundary:
            if previous_motion is None:
                previous_motion = self._render(tokens, old_plans, ctx, take)
            elif (previous_motion.num_frames != sum(p.frames for p in old_plans)
                  or previous_motion.tokens is not None and not np.array_equal(previous_motion.tokens, tokens)):
                raise UDEError(f"the previous motion ({previous_motion.num_frames} frames) is not the one "
                               "its tokens, segments and options make")
            motion = splice(previous_motion, motion, boundary)
        motion.provenance = self._provenance(plans, options, take, regenerated=index)
        return motion

    def _context(self, options: Options, progress, cancel) -> _Context:
        import torch

        return _Context(options, torch.Generator(), progress or (lambda stage, fraction: None),
                        cancel or (lambda: False))

    def _checked_tokens(self, tokens) -> np.ndarray:
        tokens = np.asarray(tokens)
        if tokens.ndim != 1 or not len(tokens) or tokens.dtype.kind not in "iu":
            raise UDEError(f"previous tokens must be a 1-D array of whole numbers, got shape {tokens.shape} "
                           f"of {tokens.dtype}")
        size = self.config.vq.codebook_size
        if tokens.min() < 0 or tokens.max() >= size:
            raise UDEError(f"previous tokens must lie in 0..{size - 1} (this model's codebook), "
                           f"got {tokens.min()}..{tokens.max()}: were they made by another model?")
        return tokens.astype(np.int64)

    def _plan(self, segments: Sequence[Segment], options: Options, fixed=()) -> list[SegmentPlan]:
        from ..conditions.audio import audio_duration

        return plan_chain(segments, options, self.config, self._raw_audio_features, audio_duration, fixed)

    def _sample_chain(self, plans: Sequence[SegmentPlan], first: int, prefix, ctx: _Context, batch: int):
        """Tokens (batch, N) of the plans in order, each segment from its own seed, the first
        after `prefix` (the segment before, or None); `first` numbers them for progress."""
        import torch

        pieces = []
        for i, p in enumerate(plans):
            ctx.progress(f"segment {first + i + 1}/{first + len(plans)}: {p.segment.kind}", 0.0)
            own = replace(ctx, generator=torch.Generator().manual_seed(p.seed))
            if p.segment.kind == "text":
                toks = self._text_tokens(p.segment, p.tokens, prefix, own, batch)
            else:
                toks = self._music_tokens(p.segment, p.raw, prefix, own, batch)
            pieces.append(toks)
            prefix = toks[:, -PREFIX_TOKENS:]
        return torch.cat(pieces, dim=1)

    def _render(self, tokens, plans: Sequence[SegmentPlan], ctx: _Context, take: int) -> Motion:
        """One take's tokens (N,) -> its Motion. The same tokens, plans and options always give
        the same motion (the diffusion decoder draws from the take's own seed), so that
        regenerate can render a previous take again and keep its frames."""
        import torch

        o, d = ctx.options, self.config.downsample
        own = replace(ctx, generator=torch.Generator().manual_seed(decode_seed(o.seed, take)))
        frames = self._decode(torch.as_tensor(np.asarray(tokens, dtype=np.int64))[None], own,
                              self._decoder_beats(plans))
        ctx.progress("decoding", 1.0)
        m = self._motions(frames)[0]
        spans, first = [], 0  # (first frame, end frame, output frames, sync) per segment
        for p in plans:
            spans.append((first, first + p.tokens * d, p.frames, p.sync))
            first += p.tokens * d
        if any(sync is not None or end - start != out for start, end, out, sync in spans):
            m = beatsync.apply(m, spans, o.beat_accent)
        ends = np.cumsum([p.frames for p in plans])
        kinds = [KIND_TEXT if p.segment.kind == "text" else KIND_AUDIO for p in plans]
        m.segments = np.array([(e - p.frames, e, k) for p, e, k in zip(plans, ends, kinds)], dtype=np.int64)
        m.tokens = np.asarray(tokens, dtype=np.int64)
        m.texts = [p.segment.prompt if p.segment.kind == "text" else Path(p.segment.path).name for p in plans]
        if o.cleanup:
            from ..post.cleanup import clean_motion

            m = clean_motion(m)
        return m

    @property
    def model_info(self) -> dict:
        """The model's name, version (a hash of its files) and licence, for provenance."""
        if self._model_info is None:
            self._model_info = model_info(self.bundle)
        return self._model_info

    def _provenance(self, plans, options: Options, take: int, regenerated: int | None = None) -> dict:
        resolved = {"top_k": self.config.top_k if options.top_k is None else options.top_k,
                    "audio_hop": options.audio_hop or self.config.audio_hop,
                    "drafts": self._drafts(options), "music_drafts": self._music_drafts(options)}
        if options.decoder == "dmd":
            resolved["steps"] = options.steps or self.config.dmd.sample_steps
        return provenance_record(self.model_info, plans, options, take, fps=self.config.fps,
                                 resolved=resolved, regenerated=regenerated)

    # --- conveniences -----------------------------------------------------------------
    def text(self, prompt: str, seconds: float = 4.0, **options) -> list[Motion]:
        return self.generate([Segment("text", prompt=prompt, seconds=seconds)], Options(**options))

    def audio(self, path: str, start: float | None = None, end: float | None = None, **options) -> list[Motion]:
        return self.generate([Segment("audio", path=str(path), start=start, end=end)], Options(**options))

