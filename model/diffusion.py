"""DDPM forward process (Ho et al. 2020) with x0-prediction, restricted to the foreground.

The paper (Sec. 3.1): q(x_t | x_0) = N(sqrt(abar_t) x_0, (1 - abar_t) I), t ~ U{1..T}, and the
networks predict x_0. Background (mask 0) is not part of the observation set: it holds
normalise.BACKGROUND in x_0, x_t and every prediction, and losses ignore it, so noise is only
ever added inside the mask.
"""
from __future__ import annotations

import math

import torch

from .config import DiffusionConfig
from .normalise import BACKGROUND


def betas_for(cfg: DiffusionConfig) -> torch.Tensor:
    """beta_1 .. beta_T (float64)."""
    if cfg.schedule == "linear":
        return torch.linspace(cfg.beta_start, cfg.beta_end, cfg.timesteps, dtype=torch.float64)
    if cfg.schedule == "cosine":  # Nichol & Dhariwal 2021, eq. 17, s = 0.008
        steps = torch.arange(cfg.timesteps + 1, dtype=torch.float64) / cfg.timesteps
        abar = torch.cos((steps + 0.008) / 1.008 * math.pi / 2) ** 2
        return (1 - abar[1:] / abar[:-1]).clamp(max=0.999)
    raise ValueError(f"diffusion.schedule {cfg.schedule!r} is not 'linear' or 'cosine'")


class Diffusion:
    """Holds the schedule; index t runs 1..T as in the paper (alphas_cumprod[t - 1] is abar_t)."""

    def __init__(self, cfg: DiffusionConfig):
        self.cfg = cfg
        self.T = cfg.timesteps
        self.betas = betas_for(cfg)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)

    def abar(self, t: torch.Tensor) -> torch.Tensor:
        """abar_t for integer t in 1..T, float32, on t's device."""
        return self.alphas_cumprod.to(t.device)[t - 1].float()

    def sample_t(self, batch: int, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
        """Training timesteps: t ~ U{1, ..., T} (the paper), or with probability ``low_t_fraction``
        t ~ U{1, ..., low_t_max} instead (docs/ambiguity.md: the low-noise steps are the only ones
        in which x_t shows a small difference such as a backpack's depth, and at U{1..T} a batch of
        two rarely holds one). The uniform draws come first, so low_t_fraction = 0 draws exactly
        what it always did."""
        t = torch.randint(1, self.T + 1, (batch,), generator=generator, device=device)
        if self.cfg.low_t_fraction > 0:
            low = torch.randint(1, self.cfg.low_t_max + 1, (batch,), generator=generator, device=device)
            pick = torch.rand(batch, generator=generator, device=device) < self.cfg.low_t_fraction
            t = torch.where(pick, low, t)
        return t

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, mask: torch.Tensor,
                 noise: torch.Tensor | None = None) -> torch.Tensor:
        """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps inside the mask; BACKGROUND outside.
        x0 (B, C, H, W), t (B,), mask (B, 1, H, W)."""
        noise = torch.randn_like(x0) if noise is None else noise
        abar = self.abar(t).view(-1, 1, 1, 1)
        xt = abar.sqrt() * x0 + (1 - abar).sqrt() * noise
        return torch.where(mask > 0, xt, torch.full_like(xt, BACKGROUND))
