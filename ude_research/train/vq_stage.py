"""The VQ stage: the motion codebook (MQ) on random windows.

With `--foot-weight` the decoder also learns the feet's contact and velocity
terms (foot_loss.py). `--decoder-only` (with `--init`) trains the decoder alone: the encoder
and the codebook stay as they were, so every token, and the UTT and DMD trained on them,
stay valid, and the decoder learns to turn the same tokens into feet that do not slide.

A config whose decoder hears the beats (`vq.beat_dims`, see vq.py) trains it on the
music pairs' beats: half of each batch is drawn from the music pairs, whose motion the data
build warped onto their music's beats, with their beats per frame (`frame_beats`); the
other half from all clips, with none, so that it still decodes text, which has none. `--speed-weight` adds
the joints' mean speed, frame by frame, against the real one (m/s, squared): the curve
whose minima are the kinematic beats the Beat Align Score looks for.
"""

from __future__ import annotations

import numpy as np

from ude_core.errors import UDEError
from ude_research.data.dataset import stratum_weights
from ude_research.train.options import COLUMNS
from ude_research.train.foot_loss import motion_norm
from ude_research.train.run import make_optimizer, optimizer_step


class VQStage:
    def __init__(self, run):
        import torch

        from ude_core.models.bundle import build_module

        self.run = run
        cfg, ds = run.cfg, run.ds
        if run.window % cfg.downsample or run.window < cfg.downsample:
            raise UDEError(f"--window {run.window} must be a positive multiple of {cfg.downsample} frames")
        self.clips = [c for c in ds.split("train") if c.length >= run.window]
        if not self.clips:
            raise UDEError(f"no training clip in {ds.root} is as long as the {run.window}-frame window; "
                           "use a smaller --window")
        self.music = [c for c in self.clips if c.has_audio] if cfg.vq.beat_dims else []
        if cfg.vq.beat_dims and not self.music:
            raise UDEError(f"the config's decoder hears beats (vq.beat_dims) but {ds.root} has no music pair "
                           f"of {run.window} frames to learn them from")
        self.val_clips = [c for c in ds.split("val") if c.length >= run.window]
        self.p = stratum_weights(self.clips, run.opts.balance)
        torch.manual_seed(run.opts.seed)
        self.vq = build_module("vq", cfg).to(run.dist.device).train()
        self.decoder_only = run.opts.decoder_only
        if self.decoder_only:
            if not run.opts.init:
                raise UDEError("--decoder-only fine-tunes a trained VQ: give the bundle with --init")
            for p in (*self.vq.encoder.parameters(), *self.vq.quantizer.parameters()):
                p.requires_grad_(False)
        self.model = run.dist.wrap(self.vq)
        self.modules = {"vq": self.vq}
        self.optimizers = {"vq": make_optimizer(self.vq, run.lr, run.opts.weight_decay)}
        self.foot_weight = run.opts.foot_weight
        self.speed_weight = run.opts.speed_weight
        if self.speed_weight > 0 and cfg.frame_dim != 147:
            raise UDEError(f"--speed-weight needs the rot6d layout (147 channels), the config has {cfg.frame_dim}")
        self.norm = motion_norm(run)
        self.counts = torch.zeros(cfg.codebook_size, device=run.dist.device)
        self.restarted = 0

    def buffers(self) -> dict:
        """Quantizer training state (usage since the last restart, restart pool), kept in the
        checkpoint so a resumed run restarts the same codes an uninterrupted one would."""
        q = self.vq.quantizer
        return {"usage": q.usage, "pool": q.pool, "pool_filled": q.pool_filled}

    def set_buffers(self, tensors: dict) -> None:
        q = self.vq.quantizer
        q.usage.copy_(tensors["usage"] if self.run.dist.main else 0 * tensors["usage"])
        q.pool = tensors["pool"].clone()
        q.pool_filled.copy_(tensors["pool_filled"])

    def train_step(self, step: int, fresh_start: bool) -> dict:
        import torch

        run = self.run
        x, beats = self._batch()
        recon, losses, idx = self.model(x, beats)
        loss = self._with_feet(recon, x, losses)
        if self.speed_weight > 0:
            losses["speed"] = speed_loss(recon, x, *self.norm, self.run.cfg.fps)
            loss = loss + self.speed_weight * losses["speed"]
        optimizer_step(loss, self.vq, self.optimizers["vq"], run.opts.grad_clip)
        self.counts += torch.bincount(idx.flatten(), minlength=self.counts.numel())
        every = run.opts.restart_every
        if not self.decoder_only and ((fresh_start and step == 0) or (every > 0 and (step + 1) % every == 0)):
            self.restarted += self._restart(step)
        return {k: v for k, v in losses.items() if k in COLUMNS["vq"]}

    def _batch(self):
        """Normalised windows (B, T, D) on the device, and their beats per frame (B, T,
        beat_dims) for a decoder that hears them (None otherwise)."""
        import torch

        from ude_core.models.vq import frame_beats

        run, n = self.run, self.run.opts.batch
        if not self.music:
            b = run.ds.sample(self.clips, n, run.window, run.rng, self.p)
            return torch.from_numpy(b.motion).to(run.dist.device), None
        rest = run.ds.sample(self.clips, n - n // 2, run.window, run.rng, self.p)
        music = run.ds.sample(self.music, n // 2, run.window, run.rng)
        beats = np.zeros((n, run.window, self.run.cfg.vq.beat_dims), np.float32)
        for i, (clip, start, length) in enumerate(zip(music.clips, music.starts, music.lengths)):
            beats[len(rest.clips) + i, :length] = frame_beats(run.ds.window_beats(clip, start, length), length)
        x = np.concatenate([rest.motion, music.motion])
        return torch.from_numpy(x).to(run.dist.device), torch.from_numpy(beats).to(run.dist.device)

    def _with_feet(self, recon, x, losses: dict):
        """The loss to minimise: the VQ's own, plus the feet's terms where the config asks
        (added to `losses` for the log)."""
        if self.foot_weight <= 0:
            return losses["loss"]
        from ude_research.train.foot_loss import foot_loss

        extra, feet = foot_loss(recon, x, *self.norm, self.run.cfg.fps, self.foot_weight)
        losses.update(foot_contact=feet["foot_contact"], foot_vel=feet["foot_vel"])
        return losses["loss"] + extra

    def _restart(self, step: int) -> int:
        """Restart codes dead on every process: usage summed, rank 0 picks, codebook broadcast."""
        import torch

        d, q = self.run.dist, self.vq.quantizer
        d.sum_(q.usage)
        n = 0
        if d.main:
            gen = torch.Generator(device=d.device).manual_seed(self.run.opts.seed * 100003 + step)
            n = q.restart_dead_codes(generator=gen)
        else:
            q.usage.zero_()
        if d.world > 1:
            import torch.distributed as dist
            dist.broadcast(q.codebook.data, 0)
        return n

    def log_extra(self) -> dict:
        """Codebook usage over the steps since the last row (all processes)."""
        from ude_core.models.vq import codebook_usage

        counts = self.run.dist.sum_(self.counts.clone())
        self.counts.zero_()
        u = codebook_usage(histogram_indices(counts.round().long().cpu()), self.run.cfg.codebook_size)
        out = {"usage": u["usage"], "perplexity": u["perplexity"], "restarted": self.restarted}
        self.restarted = 0
        return out

    def validate(self) -> dict:
        import torch

        from ude_core.models.vq import codebook_usage

        run = self.run
        if not self.val_clips:
            return {}
        self.vq.eval()
        from ude_research.train.foot_loss import foot_losses

        rec, loss, feet, idx_all = [], [], [], []
        with torch.no_grad():
            for i in range(4):
                b = run.ds.sample(self.val_clips, run.opts.batch, run.window, np.random.default_rng(1000 + i))
                x = torch.from_numpy(b.motion).to(run.dist.device)
                recon, losses, idx = self.vq(x)
                rec.append(float(losses["rec"]))
                loss.append(float(losses["loss"]))
                if run.cfg.frame_dim == 147:  # the feet are measured whatever the weight, to compare runs
                    feet.append(float(foot_losses(recon, x, *self.norm, run.cfg.fps)["foot_contact"]))
                idx_all.append(idx.flatten().cpu())
        self.vq.train()
        usage = codebook_usage(torch.cat(idx_all), run.cfg.codebook_size)["usage"]
        out = {"val_loss": float(np.mean(loss)), "val_rec": float(np.mean(rec)), "val_usage": usage}
        return out | ({"val_foot_contact": float(np.mean(feet))} if feet else {})

    def export(self) -> dict:
        return {"vq": self.vq}


def speed_loss(recon, target, mean, std, fps: float):
    """The joints' mean speed per frame (central differences, m/s), decoded against real,
    squared and averaged: normalised windows (B, T, 147) and the dataset's (147,) stats."""
    import torch

    from ude_research.train.foot_loss import joints_from_features

    def speed(j):
        return (j[:, 2:] - j[:, :-2]).norm(dim=-1).mean(-1) * (fps / 2.0)

    with torch.no_grad():
        real = speed(joints_from_features(target * std + mean))
    return ((speed(joints_from_features(recon * std + mean)) - real) ** 2).mean()


def histogram_indices(counts):
    """A histogram back to indices, as codebook_usage takes indices."""
    import torch
    return torch.repeat_interleave(torch.arange(len(counts)), counts)
