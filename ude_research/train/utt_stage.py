"""The UTT stage: MATE + UTT by teacher forcing, then with the discriminator.

Text windows come from clips as captured and from dance's music pairings; the other
pairings, time-warped to a song, teach only music (see UTTStage.__init__).

With the UTT's additions switched on in the config:
- `retrieval`: the stage builds the retrieval index from the train clips of at least 2 s
  (their middle window's tokens, their texts' mean sentence embedding) and ships it in the
  bundle's stats; each text window is shown the clips nearest its text, never its own clip
  or its mirror, and a tenth of the windows none, so that the model works without as well.
  With `--self-retrieval SHARE`, in that share of the others the own clip's entry takes
  the first slot: otherwise the model never sees a retrieved clip that is the motion asked
  for, and the rare kinds (one kick, two punches) never even one of their kind.
  A quarter of the windows that see retrieved clips get a text that names no action
  (BLIND_TEXT), so that the model learns to read the action from them: at generation the
  retrieved clips are often right where an unseen wording is not understood.
- `audio_prompt`: a music window of a walk or run (or of a dance on held legs) always
  carries one of its clip's texts as prompt, a dance window half of the time; so music
  alone means dance, and a prompt can ask for a walk to the beat or the upper body only.
  Prompted windows get retrieval by their prompt.
- `beat_features`: each music slot hears the beat phase of its clip's music.

With `--beat-weight`, music steps also learn to slow on the beats (beat_loss.py); a
decoder that hears the beats (vq.py) is given them there, as at generation. With
`--token-noise`, the history the UTT is fed is partly random codes (tokens.corrupt_tokens);
`--music-token-noise` sets that rate for the music windows on their own. With
`--hold-music`, music windows without a prompt also learn the --init bundle's own output
(hold.py). With `--beat-reward`, music steps also draw each window themselves and reward
the draws that keep the beat (beat_reward.py); with `--beat-draws` the beat loss is taken
on those draws instead of on teacher-forced windows; --hold-music then also holds the
draws near the --init bundle.
"""

from __future__ import annotations

import numpy as np

from ude_core.errors import UDEError
from ude_research.data.dataset import is_dance, stratum_weights
from ude_research.train.foot_loss import motion_norm
from ude_research.train.hold import kl_to_teacher, load_teacher, take_rows
from ude_research.train.run import make_optimizer, optimizer_step
from ude_research.train.tokens import TokenData, corrupt_tokens, pick_rows, token_batch


RETRIEVAL_DROP = 0.1  # share of windows trained without retrieved clips
TEXT_DROP = 0.25  # share of the windows with retrieved clips that see BLIND_TEXT
BLIND_TEXT = "a person"
# An index entry shorter than 2 s (a one-second run) shows a 4-second prompt too little of
# its action; the raises that short have longer takes in the index.
RETRIEVAL_MIN_TOKENS = 10
TEXT_MIN_TOKENS = 8  # text windows take clips of at least 1.6 s (see UTTStage.__init__)


def prompt_share(clip, dance_share: float) -> float:
    """The share of a music clip's windows that carry one of its texts as prompt: a dance's
    dance_share (the rest is music alone), every other one's all. A dance on held legs is
    what its prompt asks for, never what music alone should make."""
    return dance_share if is_dance(clip) and not clip.tags.get("legs_held", False) else 1.0


def prompted(texts: list[str], shares: list[float], rng) -> np.ndarray:
    """Which music windows carry their text as prompt: those with one, each with its clip's
    share; without rng (validation) only those whose share is whole."""
    return np.array([bool(t) and (s == 1.0 or (rng is not None and rng.random() < s)) for t, s in zip(texts, shares)])


class TextCache:
    """Frozen text encoder outputs per distinct string (fp16 on the CPU)."""

    def __init__(self, encoder):
        self.encoder, self.store = encoder, {}

    def _fill(self, texts, batch: int = 128):
        # by length, so that a batch pads little: tens of thousands of texts take minutes
        missing = sorted({t for t in texts if t not in self.store}, key=lambda t: (len(t), t))
        for i in range(0, len(missing), batch):
            part = missing[i:i + batch]
            hidden, mask = self.encoder.encode(part)
            for j, t in enumerate(part):
                self.store[t] = hidden[j, : int(mask[j].sum())].half().cpu()

    def sentences(self, texts: list[str]):
        """(N, D) unit sentence embeddings (conditions.retrieval.sentence_embedding)."""
        import torch

        self._fill(texts)
        return torch.nn.functional.normalize(torch.stack([self.store[t].float().mean(0) for t in texts]), dim=-1)

    def batch(self, texts: list[str], device):
        import torch

        self._fill(texts)
        length = max(len(self.store[t]) for t in texts)
        feats = torch.zeros(len(texts), length, self.encoder.dim)
        mask = torch.zeros(len(texts), length, dtype=torch.bool)
        for i, t in enumerate(texts):
            h = self.store[t]
            feats[i, : len(h)], mask[i, : len(h)] = h.float(), True
        return feats.to(device), mask.to(device)


def generator_module(mate, utt, per_token: int):
    """MATE + UTT as one module, so DistributedDataParallel sees one forward per step."""
    import torch.nn as nn

    from ude_core.models.utt import audio_slots

    class Generator(nn.Module):
        def __init__(self):
            super().__init__()
            self.mate, self.utt = mate, utt

        def forward(self, features, mask, modality, tokens, retrieved=None, prompt=None, beats=None, history=None):
            """prompt: (text features, mask, row weights (B, 1)) of music windows' prompts."""
            glob, seq, seq_mask = self.mate(features, mask, modality)
            slots = audio_slots(seq, per_token, beats) if modality == "audio" else None
            kw = {}
            if prompt is not None:
                kw = dict(prompt=self.mate(prompt[0], prompt[1], "text")[0], prompt_weight=prompt[2])
            return glob, self.utt(glob, seq, seq_mask, tokens, slots=slots, retrieved=retrieved, history=history,
                                  **kw)

    return Generator()


class UTTStage:
    def __init__(self, run, vq_key: str):
        import torch

        from ude_core.models.bundle import build_module, load_bundle

        self.run, cfg, ds = run, run.cfg, run.ds
        data = TokenData(run, vq_key)
        self.tok, self.pools = data.tok, data.pools
        # A music pairing is its clip warped to a song's tempo: a run slowed to 1.6 m/s that
        # still says "runs fast" teaches the words a pace they do not mean. So text windows
        # take clips as captured; dance, whose words say nothing of its pace and most of
        # whose motion is in the pairings, keeps them.
        # A clip under 1.6 s (CMU's one-second runs, "a person runs") teaches its words only
        # the first steps of a prompt's seconds, and the model then wanders off for the rest.
        for s in ("train", "val"):
            self.pools[s, "text"] = [i for i in self.pools[s, "text"]
                                     if (not ds.clips[i].has_audio or is_dance(ds.clips[i]))
                                     and ds.clips[i].length // cfg.downsample >= TEXT_MIN_TOKENS]
        ratio = run.opts.audio_ratio  # from 0 to 1 (train.py checks)
        for s in ("train", "val"):  # --audio-ratio 0 or 1 trains (and validates) one modality only
            if ratio == 0.0:
                self.pools[s, "audio"] = []
            if ratio == 1.0:
                self.pools[s, "text"] = []
        if not self.pools["train", "text"] and not self.pools["train", "audio"]:
            raise UDEError(f"dataset {ds.root} has no training clip with "
                           + ("music" if ratio == 1.0 else "text" if ratio == 0.0 else "text or music"))
        self.p = {k: stratum_weights([ds.clips[i] for i in v], run.opts.balance) for k, v in self.pools.items()}
        self.audio_ratio = 0.0 if not self.pools["train", "audio"] else 1.0 if not self.pools["train", "text"] \
            else ratio
        self.texts = None
        if self.pools["train", "text"] or self.pools["val", "text"]:
            from ude_core.conditions.text import load_text_encoder

            enc = run.opts.text_encoder or load_text_encoder(cfg.text_encoder, run.opts.text_weights)
            if enc.id != cfg.text_encoder or enc.dim != cfg.text_dim:
                raise UDEError(f"config wants text encoder {cfg.text_encoder} ({cfg.text_dim}), "
                               f"got {enc.id} ({enc.dim})")
            self.texts = TextCache(enc.to(run.dist.device))
        dev = run.dist.device
        self.vq = load_bundle(run.out, only=("vq",), device=dev).vq.eval().requires_grad_(False)
        torch.manual_seed(run.opts.seed)
        self.mate = build_module("mate", cfg).to(dev).train()
        self.utt = build_module("utt", cfg).to(dev).train()
        self.disc = build_module("discriminator", cfg).to(dev).train()
        self.gen_core = generator_module(self.mate, self.utt, cfg.audio_per_token)
        # one modality per step: the other modality's input projection gets no gradient
        self.gen = run.dist.wrap(self.gen_core, find_unused=True)
        self.disc_ddp = run.dist.wrap(self.disc)
        self.modules = {"mate": self.mate, "utt": self.utt, "discriminator": self.disc}
        self.optimizers = {"gen": make_optimizer(self.gen_core, run.lr, run.opts.weight_decay),
                           "disc": make_optimizer(self.disc, run.lr, run.opts.weight_decay, betas=(0.5, 0.9))}
        # a clip, its mirror and its music pairings share a group: retrieval never crosses it
        self.group = [c.tags.get("original", c.name) for c in ds.clips]
        names = {g: k for k, g in enumerate(sorted(set(self.group)))}
        self.group = [names[g] for g in self.group]
        self.index = self._build_index() if cfg.utt.retrieval else None
        self.beat_weight = run.opts.beat_weight if self.pools["train", "audio"] else 0.0
        if self.beat_weight > 0 and cfg.frame_dim != 147:
            raise UDEError(f"--beat-weight needs the rot6d layout (147 channels), the config has {cfg.frame_dim}")
        self.norm = motion_norm(run)
        self.hold = run.opts.hold_music if self.pools["train", "audio"] else 0.0
        self.teacher = load_teacher(run, generator_module) if self.hold > 0 else None
        self.reward = run.opts.beat_reward if self.pools["train", "audio"] else 0.0
        if self.reward > 0 and cfg.frame_dim != 147:
            raise UDEError(f"--beat-reward needs the rot6d layout (147 channels), the config has {cfg.frame_dim}")
        self.beat_draws = run.opts.beat_draws and self.beat_weight > 0
        if run.opts.beat_draws and run.opts.beat_weight <= 0:
            raise UDEError("--beat-draws takes the beat loss on the UTT's own draws: give --beat-weight too")
        if (self.reward > 0 or self.beat_draws) and run.dist.world > 1:
            raise UDEError("--beat-reward and --beat-draws train in one process only (no torchrun)")
        self.adv = run.opts.adv and cfg.utt.adv_weight > 0
        self.adv_start = run.opts.adv_start if run.opts.adv_start is not None else run.opts.steps // 5
        self.used_adv = False

    def _build_index(self):
        """The retrieval index over the train clips without music (see the module docstring)."""
        import torch

        from ude_core.conditions.retrieval import RetrievalIndex
        from ude_research.train.run import say

        ds, r = self.run.ds, self.run.cfg.utt.retrieval_tokens
        clips = [i for i in self.pools["train", "text"] if not ds.clips[i].has_audio
                 and ds.clips[i].length // self.run.cfg.downsample >= RETRIEVAL_MIN_TOKENS]
        if not clips or self.texts is None:
            raise UDEError("utt.retrieval needs train clips with texts")
        # encoding every text takes minutes on a CPU: a resume reuses the index while the
        # dataset, the tokens and the text encoder stay the same
        cache = self.run.out / "train" / "retrieval.npz"
        with np.load(self.run.out / "train" / "tokens.npz", allow_pickle=False) as z:
            key = f"{z['key']}:{self.run.cfg.text_encoder}:{r}:{len(clips)}:middle"
        if cache.is_file():
            with np.load(cache, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return RetrievalIndex(*(torch.from_numpy(z[k]) for k in ("embeddings", "tokens", "lengths",
                                                                           "groups")))
        say(self.run, f"retrieval index: encoding the texts of {len(clips)} train clips")
        self.texts.sentences([t for ci in clips for t in ds.clips[ci].texts if t.strip()])  # full batches
        emb, tokens, lengths = [], torch.zeros(len(clips), r, dtype=torch.long), []
        for k, ci in enumerate(clips):
            texts = [t for t in ds.clips[ci].texts if t.strip()]
            emb.append(torch.nn.functional.normalize(self.texts.sentences(texts).mean(0), dim=0))
            t = self._middle_tokens(ci)
            tokens[k, :len(t)] = torch.from_numpy(t)
            lengths.append(len(t))
        index = RetrievalIndex(torch.stack(emb), tokens, torch.tensor(lengths),
                               torch.tensor([self.group[ci] for ci in clips]))
        if self.run.dist.main:
            from ude_core.errors import atomic_output

            with atomic_output(cache) as tmp, open(tmp, "wb") as f:
                np.savez(f, key=np.array(key), **{k: getattr(index, k).numpy() for k in
                                                  ("embeddings", "tokens", "lengths", "groups")})
        return index

    def _middle_tokens(self, ci: int) -> np.ndarray:
        """A clip's index entry: the tokens of its middle window (a long clip, a minute of
        dance, often starts standing still), at most retrieval_tokens of them."""
        rows = self.tok.rows(ci)
        row = int(rows[len(rows) // 2])
        start, count = self.tok.table[row, 2], self.tok.table[row, 3]
        return np.asarray(self.tok.tokens[start:start + count][:self.run.cfg.utt.retrieval_tokens], np.int64)

    def _retrieved(self, texts: list[str], clip_ids: list[int], keep, own=None):
        """Retrieved tokens for the windows' texts, never from the window's own clip, except
        where `own` (B,) is True: there the own clip's entry takes the first slot."""
        import torch

        if self.index is None:
            return None
        groups = torch.tensor([self.group[ci] for ci in clip_ids])
        entries = self.index.nearest(self.texts.sentences(texts), self.run.cfg.utt.retrieval, groups,
                                     distinct=self.run.cfg.utt.retrieval_distinct)
        tokens, mask = self.index.gather(entries, torch.as_tensor(keep))
        for i in np.flatnonzero(own if own is not None else []):
            t = torch.from_numpy(self._middle_tokens(clip_ids[i]))
            tokens[i, 1:], mask[i, 1:] = tokens[i, :-1].clone(), mask[i, :-1].clone()
            tokens[i, 0], mask[i, 0] = 0, False
            tokens[i, 0, :len(t)], mask[i, 0, :len(t)] = t, bool(keep[i])
        return tokens.to(self.run.dist.device), mask.to(self.run.dist.device)

    def _texts(self, spans, rng) -> list[str]:
        """One of each window's clip texts ("" for a clip without)."""
        ds, texts = self.run.ds, []
        for ci, _, _ in spans:
            options = [t for t in ds.clips[ci].texts if t.strip()]
            if not options:
                texts.append("")
                continue
            texts.append(options[int(rng.integers(0, len(options)))] if rng is not None else options[0])
        return texts

    def condition(self, modality: str, rows: list[int], spans, rng):
        """MATE input for the windows and the UTT keywords: (features, mask, extra), where
        extra holds retrieved tokens, music prompts and beat slots as the config asks."""
        import torch

        ds, dev, cfg = self.run.ds, self.run.dist.device, self.run.cfg
        clip_ids = [ci for ci, _, _ in spans]
        extra = {}
        if modality == "text":
            texts = self._texts(spans, rng)
            keep = np.ones(len(texts), bool) if rng is None else rng.random(len(texts)) >= RETRIEVAL_DROP
            share = self.run.opts.self_retrieval
            # no draw at 0, so that a run without it takes the same random windows as before
            own = None if rng is None or share <= 0 else keep & (rng.random(len(texts)) < share)
            extra["retrieved"] = self._retrieved(texts, clip_ids, keep, own)
            if self.index is not None and rng is not None:
                blind = keep & (rng.random(len(texts)) < TEXT_DROP)
                texts = [BLIND_TEXT if b else t for t, b in zip(texts, blind)]
            return (*self.texts.batch(texts, dev), extra)
        from ude_core.conditions.audio import BEAT_COLUMN
        from ude_core.models.utt import beat_slots

        per = cfg.audio_per_token
        n = max(s[2] for s in spans) * per
        audio = np.zeros((len(rows), n, ds.audio.shape[1]), np.float32)
        mask = np.zeros((len(rows), n), bool)
        beats = torch.zeros(len(rows), n // per, 4)
        for i, (ci, start, k) in enumerate(spans):
            clip = ds.clips[ci]
            a = clip.audio_start + start * per // cfg.downsample
            chunk = np.asarray(ds.audio[a:a + k * per])
            audio[i, :len(chunk)], mask[i, :len(chunk)] = ds.normalise_audio(chunk), True
            if cfg.utt.beat_features:  # the whole clip's beats, as generation sees the whole song
                column = np.array(ds.audio[clip.audio_start:clip.audio_start + clip.length * per // cfg.downsample,
                                             BEAT_COLUMN], np.float32)
                slots = beat_slots(torch.from_numpy(column)[None], per)[0]
                part = slots[start // cfg.downsample:start // cfg.downsample + k]
                beats[i, :len(part)] = part
        if cfg.utt.beat_features:
            extra["beats"] = beats.to(dev)
        if cfg.utt.audio_prompt and self.texts is not None:
            texts = self._texts(spans, rng)
            # validation prompts walks and runs, never a dance, whatever --dance-prompt says
            dance_share = self.run.opts.dance_prompt if rng is not None else 0.0
            keep = prompted(texts, [prompt_share(ds.clips[ci], dance_share) for ci in clip_ids], rng)
            if keep.any():
                filler = next(t for t, k in zip(texts, keep) if k)  # rows without a prompt weigh 0
                texts = [t or filler for t in texts]
                feats, fmask = self.texts.batch(texts, dev)
                weight = torch.from_numpy(keep.astype(np.float32))[:, None].to(dev)
                extra["prompt"] = (feats, fmask, weight)
                extra["retrieved"] = self._retrieved(texts, clip_ids, keep)
        return torch.from_numpy(audio).to(dev), torch.from_numpy(mask).to(dev), extra

    def _beat_frames(self, spans, frames: int):
        """(B, frames) True on each music window's motion frames nearest a beat of its music."""
        import torch

        ds, d, out = self.run.ds, self.run.cfg.downsample, torch.zeros(len(spans), frames, dtype=torch.bool)
        for i, (ci, start, k) in enumerate(spans):
            at = np.rint(ds.window_beats(ds.clips[ci], start, k * d)).astype(np.int64)
            out[i, at[at < frames]] = True
        return out.to(self.run.dist.device)

    def _decoder_beats(self, spans, frames: int):
        """(B, frames, beat_dims) beats of each music window for a decoder that hears them
        (vq.frame_beats, as generation gives them), else None."""
        import torch

        from ude_core.models.vq import frame_beats

        dims, d = self.run.cfg.vq.beat_dims, self.run.cfg.downsample
        if not dims:
            return None
        ds, out = self.run.ds, np.zeros((len(spans), frames, dims), np.float32)
        for i, (ci, start, k) in enumerate(spans):
            out[i, :k * d] = frame_beats(ds.window_beats(ds.clips[ci], start, k * d), k * d)
        return torch.from_numpy(out).to(self.run.dist.device)

    def train_step(self, step: int, fresh_start: bool) -> dict:
        import torch
        import torch.nn.functional as F

        from ude_core.models.discriminator import discriminator_loss, generator_loss

        run = self.run
        # the same modality on every process (a step-seeded draw), its own windows per process
        modality = "audio" if np.random.default_rng((run.opts.seed, step)).random() < self.audio_ratio else "text"
        size = (run.opts.audio_batch or run.opts.batch) if modality == "audio" else run.opts.batch
        rows = pick_rows(self.tok, self.pools["train", modality], size, run.rng, self.p["train", modality])
        tokens, tmask, spans = token_batch(run, self.tok, rows)
        feats, fmask, extra = self.condition(modality, rows, spans, run.rng)
        noise = run.opts.token_noise
        if modality == "audio" and run.opts.music_token_noise is not None:
            noise = run.opts.music_token_noise
        if noise > 0:
            extra["history"] = corrupt_tokens(tokens, noise, run.cfg.vq.codebook_size, run.rng)
        glob, logits = self.gen(feats, fmask, modality, tokens, **extra)
        ce = F.cross_entropy(logits[tmask], tokens[tmask])
        acc = (logits.argmax(-1) == tokens)[tmask].float().mean()
        out = {f"ce_{modality}": ce, f"acc_{modality}": acc}
        loss = ce
        if modality == "audio" and self.teacher is not None:
            hold = self._hold(feats, fmask, tokens, tmask, extra, logits)
            if hold is not None:
                loss = loss + self.hold * hold
                out["hold"] = hold
        if modality == "audio" and (self.reward > 0 or self.beat_draws):
            terms = self._on_draws(feats, fmask, extra, spans, tokens, tmask)
            loss = loss + self.reward * terms.get("reward_pg", 0.0) + self.hold * terms.get("reward_kl", 0.0) \
                + self.beat_weight * terms.get("beat", 0.0)
            out.update(terms)
        adv = self.adv and step >= self.adv_start
        beat = modality == "audio" and self.beat_weight > 0 and not self.beat_draws
        if adv or beat:
            # straight-through Gumbel-softmax: the decoder sees real codes, gradients the soft mix;
            # padding gets the real tokens on both sides so it tells the discriminator nothing
            probs = F.gumbel_softmax(logits, tau=1.0, hard=True)
            probs = torch.where(tmask[..., None], probs, F.one_hot(tokens, probs.shape[-1]).to(probs))
            heard = self._decoder_beats(spans, probs.shape[1] * run.cfg.downsample) if modality == "audio" else None
            fake = self.vq.decode_soft(probs, heard)
            with torch.no_grad():
                # real side through the same decoder: the losses judge token sequences, not
                # the VQ's reconstruction error, which the UTT cannot change
                real = self.vq.decode(tokens, heard)
        if beat:
            from ude_research.train.beat_loss import beat_loss

            frames = tmask.repeat_interleave(run.cfg.downsample, dim=1)
            terms = beat_loss(fake, real, self._beat_frames(spans, frames.shape[1]), frames, *self.norm)
            loss = loss + self.beat_weight * terms["beat"]
            out.update(terms)
        if adv:
            self.used_adv = True
            self.disc.requires_grad_(False)
            g_adv = generator_loss(self.disc(fake, glob.detach())[tmask])
            self.disc.requires_grad_(True)
            loss = loss + run.cfg.utt.adv_weight * g_adv
            out["adv_g"] = g_adv
        optimizer_step(loss, self.gen_core, self.optimizers["gen"], run.opts.grad_clip)
        if adv:
            g = glob.detach()
            scores = self.disc_ddp(torch.cat([real, fake.detach()]), torch.cat([g, g]))
            r, f = scores.chunk(2)
            d_loss = discriminator_loss(r[tmask], f[tmask])
            optimizer_step(d_loss, self.disc, self.optimizers["disc"], run.opts.grad_clip)
            out["adv_d"] = d_loss
        out["loss"] = loss
        return out

    def _on_draws(self, feats, fmask, extra, spans, tokens, tmask) -> dict:
        """Terms on the UTT's own draws: each music window drawn REWARD_SAMPLES times as
        generation draws it; with --beat-reward the draws are scored and their
        log-likelihood weighted by their advantage (beat_reward.py); with --beat-draws the
        beat loss is taken on them (a straight-through resample of each token given the
        draw's own past); with a teacher (--hold-music) also their KL to it."""
        import torch
        import torch.nn.functional as F

        from ude_core.models.utt import audio_slots
        from ude_research.train.beat_reward import REWARD_SAMPLES, advantages, policy_loss, sample_reward
        from ude_research.train.foot_loss import joints_from_features

        run, cfg = self.run, self.run.cfg
        rep = torch.arange(len(spans), device=feats.device).repeat_interleave(REWARD_SAMPLES)
        z = self.utt.draw_noise(len(spans), device=feats.device)  # a window's draws share its noise

        def condition(mate, utt):
            glob, seq, seq_mask = mate(feats, fmask, "audio")
            kw = {"retrieved": extra.get("retrieved")}
            if "prompt" in extra:
                p = extra["prompt"]
                kw.update(prompt=mate(p[0], p[1], "text")[0], prompt_weight=p[2])
            caches, cond_mask = utt.condition_cache(glob, seq, seq_mask, z, **kw)
            slots = audio_slots(seq, cfg.audio_per_token, extra.get("beats"))
            return [take_rows(c, rep) for c in caches], cond_mask[rep], slots[rep]

        with torch.no_grad():
            self.gen_core.eval()  # drawn as generation draws: no dropout
            caches, cond_mask, slots = condition(self.mate, self.utt)
            drawn = self.utt.sample_after(caches, cond_mask, tmask.shape[1], top_k=cfg.top_k or None, slots=slots)
            self.gen_core.train()
            frames = drawn.shape[1] * cfg.downsample
            heard = self._decoder_beats(spans, frames)  # per window
        caches, cond_mask, slots = condition(self.mate, self.utt)
        logits = self.utt.forward_after(caches, cond_mask, drawn, slots)
        out = {}
        if self.reward > 0:
            with torch.no_grad():
                motion = self.vq.decode(drawn, take_rows(heard, rep)) * self.norm[1] + self.norm[0]
                joints = joints_from_features(motion)
            rewards = []
            for i, (ci, start, k) in enumerate(spans[int(r)] for r in rep):
                beats = run.ds.window_beats(run.ds.clips[ci], start, k * cfg.downsample)
                rewards.append(sample_reward(joints[i, :k * cfg.downsample].cpu().numpy(), cfg.fps, beats, run.rng))
            adv = torch.from_numpy(advantages(rewards, REWARD_SAMPLES)).to(feats.device)
            scored = [r for r in rewards if r is not None]
            out.update(reward_pg=policy_loss(logits, drawn, tmask[rep], adv),
                       reward=torch.tensor(float(np.mean(scored)) if scored else 0.0))
        if self.beat_draws:
            from ude_research.train.beat_loss import beat_loss

            probs = F.gumbel_softmax(logits, tau=1.0, hard=True)
            fake = self.vq.decode_soft(probs, take_rows(heard, rep))
            with torch.no_grad():
                real = self.vq.decode(tokens, heard)[rep]
            valid = tmask[rep].repeat_interleave(cfg.downsample, dim=1)
            out.update(beat_loss(fake, real, self._beat_frames(spans, frames)[rep], valid, *self.norm))
        if self.teacher is not None:
            with torch.no_grad():
                caches, cond_mask, slots = condition(self.teacher.mate, self.teacher.utt)
                taught = self.teacher.utt.forward_after(caches, cond_mask, drawn, slots)
            out["reward_kl"] = kl_to_teacher(logits, taught, tmask[rep])
        return out

    def _hold(self, feats, fmask, tokens, tmask, extra, logits):
        """KL to the teacher on the music windows without a prompt (None when all have one)."""
        import torch

        alone = extra["prompt"][2][:, 0] == 0 if "prompt" in extra else torch.ones(len(tokens), dtype=torch.bool)
        rows = alone.nonzero().squeeze(1).to(tokens.device)
        if len(rows) == 0:
            return None
        with torch.no_grad():
            _, taught = self.teacher(feats[rows], fmask[rows], "audio", tokens[rows],
                                     **{k: take_rows(v, rows) for k, v in extra.items()})
        return kl_to_teacher(logits[rows], taught, tmask[rows])

    def log_extra(self) -> dict:
        return {}

    def validate(self) -> dict:
        import torch
        import torch.nn.functional as F

        run, out = self.run, {}
        self.gen_core.eval()
        with torch.no_grad():
            for modality in ("text", "audio"):
                clips = self.pools["val", modality][:64]
                if not clips:
                    continue
                rows = [int(self.tok.rows(c)[0]) for c in clips]
                ce, acc, count = 0.0, 0.0, 0
                for i in range(0, len(rows), run.opts.batch):
                    tokens, tmask, spans = token_batch(run, self.tok, rows[i:i + run.opts.batch])
                    feats, fmask, extra = self.condition(modality, rows[i:i + run.opts.batch], spans, None)
                    _, logits = self.gen_core(feats, fmask, modality, tokens, **extra)
                    k = int(tmask.sum())
                    ce += float(F.cross_entropy(logits[tmask], tokens[tmask], reduction="sum"))
                    acc += float((logits.argmax(-1) == tokens)[tmask].sum())
                    count += k
                out[f"val_ce_{modality}"], out[f"val_acc_{modality}"] = ce / count, acc / count
        self.gen_core.train()
        return out

    def export_stats(self) -> dict:
        return {} if self.index is None else self.index.to_stats()

    def export(self) -> dict:
        mods = {"mate": self.mate, "utt": self.utt}
        if self.used_adv:
            mods["discriminator"] = self.disc
        return mods
