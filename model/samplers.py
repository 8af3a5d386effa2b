"""DDIM sampling (Song et al. 2021, "Denoising Diffusion Implicit Models", eq. 12) over
observation sets, with the paper's hybrid strategies: denoise by ``generate`` (h ∘ g) or by
``render`` (g, then the implicit surface f sphere-traced), every step, every k steps, or
``generate`` everywhere and only reconstruct the surface at the end (the paper's default).

Every sampler has the same signature (k-diffusion style):

    x0 = ddim_sample(denoise, x_T, mask, diffusion, steps, eta, generator, render_every, callback)

``denoise(x_t, t, render) -> x0_pred`` is the model (``render`` says which branch); ``callback``
gets a dict per step (index, t, render, x0_pred, seconds). Per the paper, x0 predictions are
clipped to the data's range ([-1, 1], or per channel ``half_range``: model.normalise.x0_half_range)
and epsilon is re-derived from the CLIPPED x0 (diffusers' default mixes the
clipped x0 with the unclipped epsilon, which is not what DDIM's derivation assumes).
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch

from .diffusion import Diffusion
from .normalise import BACKGROUND

Denoise = Callable[[torch.Tensor, torch.Tensor, bool], torch.Tensor]
FINAL_ONLY = 0   # render_every value for "generate everywhere, reconstruct only at the end"


def ddim_timesteps(T: int, steps: int) -> list[int]:
    """``steps`` distinct timesteps from T down to 1, evenly spaced (t = 1 is always last)."""
    if not 1 <= steps <= T:
        raise ValueError(f"steps must be in [1, {T}], got {steps}")
    ts = np.unique(np.round(np.linspace(1, T, steps)).astype(int))[::-1]
    return [int(t) for t in ts]


def render_plan(steps: int, render_every: int) -> list[bool]:
    """Which of the ``steps`` denoising steps use render: every k-th step counted from the
    first (k = render_every), or none (FINAL_ONLY: the surface is reconstructed after the loop)."""
    if render_every < 0:
        raise ValueError(f"render_every must be >= 0, got {render_every}")
    if render_every == FINAL_ONLY:
        return [False] * steps
    return [(i % render_every == 0) or i == steps - 1 for i in range(steps)]


def ddim_sample(denoise: Denoise, x_T: torch.Tensor, mask: torch.Tensor, diffusion: Diffusion, steps: int,
                eta: float = 0.0, generator: list[torch.Generator] | None = None, render_every: int = FINAL_ONLY,
                callback: Callable[[dict], None] | None = None, half_range: torch.Tensor | float = 1.0) -> torch.Tensor:
    """Run DDIM from x_T (B, C, H, W) to x0; background (mask 0) stays BACKGROUND throughout.
    ``mask`` (B, 1 or C, H, W): per channel, e.g. the foreground times the observed channels.
    ``half_range``: x0 predictions are clipped to [-half_range, half_range] (a float or a tensor
    broadcasting to x_T, e.g. (1, C, 1, 1)).

    ``generator``: one torch.Generator per sample (its own noise, whatever the batch), used for
    the eta > 0 noise. Returns the last x0 prediction (= x0 at t = 1 -> 0).
    """
    timesteps = ddim_timesteps(diffusion.T, steps)
    plan = render_plan(len(timesteps), render_every)
    fg = mask > 0
    background = torch.full_like(x_T, BACKGROUND)
    x = torch.where(fg, x_T, background)
    x0 = x
    bound = torch.as_tensor(half_range, dtype=x_T.dtype, device=x_T.device)
    for index, (t, use_render) in enumerate(zip(timesteps, plan)):
        start = time.perf_counter()
        t_batch = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
        x0 = denoise(x, t_batch, use_render)
        x0 = torch.minimum(torch.maximum(x0, -bound), bound)
        abar = float(diffusion.alphas_cumprod[t - 1])
        abar_prev = float(diffusion.alphas_cumprod[timesteps[index + 1] - 1]) if index + 1 < len(timesteps) else 1.0
        eps = (x - abar ** 0.5 * x0) / (1.0 - abar) ** 0.5          # from the clipped x0
        sigma = eta * ((1 - abar_prev) / (1 - abar)) ** 0.5 * (1 - abar / abar_prev) ** 0.5
        x = abar_prev ** 0.5 * x0 + max(0.0, 1 - abar_prev - sigma ** 2) ** 0.5 * eps
        if sigma > 0:
            noise = torch.stack([torch.randn(x.shape[1:], generator=g) for g in generator]).to(x) \
                if generator is not None else torch.randn_like(x)
            x = x + sigma * noise
        x = torch.where(fg, x, background)
        x0 = torch.where(fg, x0, background)
        if callback is not None:
            callback({"index": index, "t": t, "render": use_render, "x0": x0, "x": x,
                      "seconds": time.perf_counter() - start})
    return x0


def initial_noise(shape: tuple[int, ...], seeds: list[int]) -> tuple[torch.Tensor, list[torch.Generator]]:
    """x_T for a batch whose sample i depends only on seeds[i] (best-of-N reproducible whatever
    the batching), and the generators that continue each sample's stream."""
    generators = [torch.Generator().manual_seed(int(seed)) for seed in seeds]
    return torch.stack([torch.randn(shape, generator=g) for g in generators]), generators


def guided(x0_conditional: torch.Tensor, x0_unconditional: torch.Tensor, weight: float) -> torch.Tensor:
    """Classifier-free guidance on the x0 prediction (Ho & Salimans 2022, written for x0):
    x0 = x0_uncond + w (x0_cond - x0_uncond). w = 1 is the conditional model alone, w = 0 the
    unconditional one; w > 1 extrapolates away from the unconditional prediction."""
    return x0_unconditional + weight * (x0_conditional - x0_unconditional)
