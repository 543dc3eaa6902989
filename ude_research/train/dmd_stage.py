"""The DMD stage: the diffusion decoder on (tokens, frames) windows; with `--foot-weight`,
the feet's contact and velocity terms (foot_loss.py) on its predicted x0."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ude_core.errors import UDEError
from ude_research.data.dataset import stratum_weights
from ude_research.train.foot_loss import motion_norm
from ude_research.train.run import make_optimizer, optimizer_step
from ude_research.train.tokens import TokenData, pick_rows, token_batch, window_frames


class DMDStage:
    def __init__(self, run, vq_key: str):
        import torch

        from ude_core.models.bundle import build_module
        from ude_core.models.diffusion import GaussianDiffusion

        self.run = run
        data = TokenData(run, vq_key)
        self.tok, self.train_clips, self.val_clips = data.tok, data.clips["train"], data.clips["val"]
        self.train_p = stratum_weights([run.ds.clips[i] for i in self.train_clips], run.opts.balance)
        if not self.train_clips:
            raise UDEError(f"dataset {run.ds.root} has no training clip of at least one token")
        self.diffusion = GaussianDiffusion.from_config(run.cfg.dmd)
        torch.manual_seed(run.opts.seed)
        self.dmd = build_module("dmd", run.cfg).to(run.dist.device).train()
        embed_codebook(self.dmd, run.out / "vq.safetensors")
        self.model = run.dist.wrap(self.dmd)
        self.modules = {"dmd": self.dmd}
        self.optimizers = {"dmd": make_optimizer(self.dmd, run.lr, run.opts.weight_decay)}
        self.norm = motion_norm(run)
        self.feet = {}

    def log_extra(self) -> dict:
        out, self.feet = {k: float(v) for k, v in self.feet.items()}, {}
        return out

    def _foot_terms(self, x0, mask):
        """x0_terms for the diffusion loss where the config asks for the feet's terms."""
        weight = self.run.opts.foot_weight
        if weight <= 0:
            return None
        from ude_research.train.foot_loss import foot_loss

        def terms(x0_hat):
            extra, feet = foot_loss(x0_hat, x0, *self.norm, self.run.cfg.fps, weight, mask)
            self.feet = {k: feet[k].detach() for k in ("foot_contact", "foot_vel")}
            return extra
        return terms

    def batch(self, rows):
        import torch

        run = self.run
        tokens, _, spans = token_batch(run, self.tok, rows)
        d = run.cfg.downsample
        x = np.zeros((len(rows), tokens.shape[1] * d, run.cfg.frame_dim), np.float32)
        mask = np.zeros(x.shape[:2], bool)
        for i, (ci, start, k) in enumerate(spans):
            x[i, :k * d], mask[i, :k * d] = window_frames(run.ds, run.ds.clips[ci], start, k * d), True
        dev = run.dist.device
        return tokens, torch.from_numpy(x).to(dev), torch.from_numpy(mask).to(dev)

    def train_step(self, step: int, fresh_start: bool) -> dict:
        run = self.run
        tokens, x0, mask = self.batch(pick_rows(self.tok, self.train_clips, run.opts.batch, run.rng, self.train_p))
        loss = self.diffusion.training_loss(lambda x_t, t: self.model(x_t, t, tokens), x0, mask,
                                            vel_weight=run.cfg.dmd.vel_weight, weights=self.dmd.channel_weights,
                                            x0_terms=self._foot_terms(x0, mask))
        optimizer_step(loss, self.dmd, self.optimizers["dmd"], run.opts.grad_clip)
        return {"loss": loss}

    def validate(self) -> dict:
        import torch

        run = self.run
        if not self.val_clips:
            return {}
        rows = [int(self.tok.rows(c)[0]) for c in self.val_clips[:64]]
        gen = torch.Generator(device=run.dist.device).manual_seed(0)
        self.dmd.eval()
        total, count = 0.0, 0
        with torch.no_grad():
            for i in range(0, len(rows), run.opts.batch):
                tokens, x0, mask = self.batch(rows[i:i + run.opts.batch])
                loss = self.diffusion.training_loss(lambda x_t, t: self.dmd(x_t, t, tokens), x0, mask,
                                                    generator=gen, vel_weight=run.cfg.dmd.vel_weight,
                                                    weights=self.dmd.channel_weights)
                total, count = total + float(loss) * len(tokens), count + len(tokens)
        self.dmd.train()
        return {"val_loss": total / count}

    def export(self) -> dict:
        return {"dmd": self.dmd}


def embed_codebook(dmd, vq_file: Path) -> None:
    """Start the DMD's token embedding at the VQ's code vectors when the widths match: the
    tokens' meaning is then there from step one (a resumed run loads its own weights after)."""
    import torch

    from ude_core.models.bundle import _read_safetensors

    codes = _read_safetensors(vq_file).get("quantizer.codebook")
    if codes is not None and codes.shape == dmd.tok_emb.weight.shape:
        with torch.no_grad():
            dmd.tok_emb.weight.copy_(codes)
