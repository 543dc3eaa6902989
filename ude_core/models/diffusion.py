"""Gaussian diffusion: noise schedule, training target and samplers, with no network.

Like a diffusers scheduler, this knows nothing of the model: samplers take
`model_fn(x_t, t)` (t a (B,) long tensor of step indices 0..num_steps-1), which returns
what `prediction` says: "epsilon", the noise (paper Eq. 10, the authors' release);
"sample", the clean x0 (as MDM does for motion); or "v" = sqrt(abar) eps - sqrt(1 - abar) x0
(Salimans & Ho 2022). Predicting epsilon, a network must be nearly exact at the noisiest
steps, where x0 = (x_t - sqrt(1 - abar) eps) / sqrt(abar) multiplies its error by up to
1 / sqrt(abar_T) = 100 (a short run's samples drift away); predicting x0, it must copy
x_t at the cleanest steps, and each frame's own error shows as jitter, which the
velocity term of `training_loss` removes; v lies between the two. DDPM uses the
fixed-small variance (the posterior variance beta~_t), as the authors' release; DDIM
runs on any number of evenly spaced steps, and with steps = num_steps and eta = 1 it is
the same sampler.

Both samplers can hold some channels to known clean values (`known`, imputation as in
MDM's editing): at every step the prediction's x0 takes the known values there and its
noise is recomputed to match, so x_t stays on the path that ends exactly at them while
the network fills in the rest around them.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from ..errors import Cancelled

ModelFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Known = tuple[torch.Tensor, torch.Tensor]  # (clean values (B, T, D), bool mask broadcasting to them)
PREDICTIONS = ("epsilon", "sample", "v")


def _masked_mean(err: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return err.mean()
    w = mask.to(err.dtype).view(*mask.shape, *([1] * (err.dim() - mask.dim()))).expand_as(err)
    return (err * w).sum() / w.sum().clamp_min(1)


class GaussianDiffusion:
    def __init__(self, num_steps: int = 1000, schedule: str = "linear", beta_start: float = 1e-4,
                 beta_end: float = 0.02, prediction: str = "epsilon"):
        if num_steps < 1:
            raise ValueError(f"diffusion needs at least one step, got {num_steps}")
        if prediction not in PREDICTIONS:
            raise ValueError(f"unknown diffusion prediction {prediction!r} (epsilon, sample or v)")
        if schedule == "linear":
            betas = torch.linspace(beta_start, beta_end, num_steps, dtype=torch.float64)
        elif schedule == "cosine":  # Nichol & Dhariwal 2021
            s = 0.008
            u = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
            f = torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2
            betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
        else:
            raise ValueError(f"unknown diffusion schedule {schedule!r} (linear or cosine)")
        self.num_steps, self.prediction = num_steps, prediction
        self.betas = betas
        self.alphas = 1.0 - betas
        self.alpha_bar = torch.cumprod(self.alphas, 0)
        self.alpha_bar_prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alpha_bar[:-1]])
        self.posterior_variance = betas * (1 - self.alpha_bar_prev) / (1 - self.alpha_bar)

    @classmethod
    def from_config(cls, cfg) -> "GaussianDiffusion":
        """From a DMDConfig."""
        return cls(cfg.num_steps, cfg.schedule, cfg.beta_start, cfg.beta_end, cfg.prediction)

    @staticmethod
    def _at(values: torch.Tensor, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """values[t] shaped to broadcast against x (B, ...)."""
        v = values.to(x.device)[t.to(x.device)].to(x.dtype)
        return v.view(-1, *([1] * (x.dim() - 1)))

    # forward process and training ------------------------------------------------------
    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t ~ q(x_t | x_0) = N(sqrt(abar_t) x0, (1 - abar_t) I), paper Eq. 9."""
        return self._at(self.alpha_bar.sqrt(), t, x0) * x0 + self._at((1 - self.alpha_bar).sqrt(), t, x0) * noise

    def sample_timesteps(self, batch: int, generator=None, device=None) -> torch.Tensor:
        return torch.randint(0, self.num_steps, (batch,), generator=generator, device=device)

    def training_loss(self, model_fn: ModelFn, x0: torch.Tensor, mask: torch.Tensor | None = None,
                      t: torch.Tensor | None = None, noise: torch.Tensor | None = None,
                      generator=None, vel_weight: float = 0.0, weights: torch.Tensor | None = None,
                      x0_terms: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
        """MSE against the noise, x0 or v, as `prediction` says; mask (B, T) True where a
        frame counts, weights (D,) per channel or None. vel_weight > 0 adds the MSE of the
        predicted x0's frame-to-frame differences (MDM's velocity loss), which a per-frame
        loss leaves free: jitter. x0_terms(x0_hat) adds any other loss on the predicted x0
        (the trainer's foot terms)."""
        if t is None:
            t = self.sample_timesteps(x0.shape[0], generator, x0.device)
        if noise is None:
            noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        x_t = self.q_sample(x0, t, noise)
        out = model_fn(x_t, t)
        target = {"epsilon": noise, "sample": x0}.get(self.prediction)
        if target is None:
            target = self._at(self.alpha_bar.sqrt(), t, x0) * noise - self._at((1 - self.alpha_bar).sqrt(), t, x0) * x0
        w = 1.0 if weights is None else weights
        loss = _masked_mean((out - target) ** 2 * w, mask)
        if vel_weight:
            x0_hat = self.eps_and_x0(out, x_t, t)[1]
            vel = (x0_hat.diff(dim=1) - x0.diff(dim=1)) ** 2 * w
            loss = loss + vel_weight * _masked_mean(vel, None if mask is None else mask[:, 1:] & mask[:, :-1])
        if x0_terms is not None:
            loss = loss + x0_terms(self.eps_and_x0(out, x_t, t)[1])
        return loss

    def eps_and_x0(self, out: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The network's output at steps t (B,) as both (eps, x0)."""
        a, s = self._at(self.alpha_bar.sqrt(), t, x_t), self._at((1 - self.alpha_bar).sqrt(), t, x_t)
        if self.prediction == "epsilon":
            return out, (x_t - s * out) / a
        if self.prediction == "sample":
            return (x_t - a * out) / s, out
        return s * x_t + a * out, a * x_t - s * out

    def _predict(self, model_fn: ModelFn, x_t: torch.Tensor, t: torch.Tensor,
                 known: Known | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(eps, x0) at steps t, with the known channels imputed."""
        eps, x0 = self.eps_and_x0(model_fn(x_t, t), x_t, t)
        if known is None:
            return eps, x0
        values, mask = known
        x0 = torch.where(mask.to(x0.device), values.to(x0), x0)
        a, s = self._at(self.alpha_bar.sqrt(), t, x_t), self._at((1 - self.alpha_bar).sqrt(), t, x_t)
        return (x_t - a * x0) / s, x0

    # samplers --------------------------------------------------------------------------
    def ddpm_sample(self, model_fn: ModelFn, shape, generator=None, device=None, dtype=torch.float32,
                    progress: Callable[[int, int], None] | None = None,
                    cancel: Callable[[], bool] | None = None, x_T: torch.Tensor | None = None,
                    known: Known | None = None) -> torch.Tensor:
        """Ancestral sampling over all steps with the fixed-small variance."""
        x = torch.randn(shape, generator=generator, device=device, dtype=dtype) if x_T is None else x_T.clone()
        total = self.num_steps
        for i, step in enumerate(reversed(range(total))):
            if cancel is not None and cancel():
                raise Cancelled("generation cancelled")
            t = torch.full((x.shape[0],), step, dtype=torch.long, device=x.device)
            eps, _ = self._predict(model_fn, x, t, known)
            beta, ab = float(self.betas[step]), float(self.alpha_bar[step])
            x = (x - beta / math.sqrt(1 - ab) * eps) / math.sqrt(1 - beta)
            if step > 0:
                noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
                x = x + math.sqrt(float(self.posterior_variance[step])) * noise
            if progress is not None:
                progress(i + 1, total)
        return x

    def ddim_timesteps(self, steps: int) -> list[int]:
        """`steps` evenly spaced step indices from 0 to num_steps - 1, ascending."""
        if not 1 <= steps <= self.num_steps:
            raise ValueError(f"DDIM steps must be in 1..{self.num_steps}, got {steps}")
        if steps == 1:
            return [self.num_steps - 1]
        return sorted({round(i * (self.num_steps - 1) / (steps - 1)) for i in range(steps)})

    def ddim_sample(self, model_fn: ModelFn, shape, steps: int = 50, eta: float = 0.0, generator=None,
                    device=None, dtype=torch.float32, progress: Callable[[int, int], None] | None = None,
                    cancel: Callable[[], bool] | None = None, x_T: torch.Tensor | None = None,
                    known: Known | None = None) -> torch.Tensor:
        """DDIM (Song et al. 2021); eta = 0 deterministic, eta = 1 DDPM-like noise."""
        x = torch.randn(shape, generator=generator, device=device, dtype=dtype) if x_T is None else x_T.clone()
        ts = self.ddim_timesteps(steps)[::-1]
        for i, step in enumerate(ts):
            if cancel is not None and cancel():
                raise Cancelled("generation cancelled")
            t = torch.full((x.shape[0],), step, dtype=torch.long, device=x.device)
            eps, x0 = self._predict(model_fn, x, t, known)
            ab = float(self.alpha_bar[step])
            ab_prev = float(self.alpha_bar[ts[i + 1]]) if i + 1 < len(ts) else 1.0
            sigma = eta * math.sqrt((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev))
            x = math.sqrt(ab_prev) * x0 + math.sqrt(max(1 - ab_prev - sigma ** 2, 0.0)) * eps
            if sigma > 0:
                x = x + sigma * torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
            if progress is not None:
                progress(i + 1, len(ts))
        return x

    def sample(self, model_fn: ModelFn, shape, sampler: str = "ddim", steps: int | None = None, **kw) -> torch.Tensor:
        """Dispatch by name, as DMDConfig.sampler / sample_steps say."""
        if sampler == "ddpm":
            return self.ddpm_sample(model_fn, shape, **kw)
        if sampler == "ddim":
            return self.ddim_sample(model_fn, shape, steps or self.num_steps, **kw)
        raise ValueError(f"unknown sampler {sampler!r} (ddpm or ddim)")
