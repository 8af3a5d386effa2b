"""model/diffusion.py against closed forms written here: the betas and alpha-bar of both schedules,
the 1-based index t, the moments of q(x_t | x_0) over many draws, and t ~ U{1..T}."""
from __future__ import annotations

import math

import pytest
import torch

from model.config import DiffusionConfig
from model.diffusion import Diffusion
from model.normalise import BACKGROUND

T = 1000


def linear_abar(t: int, start: float = 1e-4, end: float = 2e-2) -> float:
    """DDPM's linear schedule by hand: beta_s = start + (end - start) (s - 1) / (T - 1), abar_t = prod (1 - beta_s)."""
    return math.prod(1.0 - (start + (end - start) * (s - 1) / (T - 1)) for s in range(1, t + 1))


def cosine_abar(t: int, s: float = 0.008) -> float:
    """Nichol & Dhariwal eq. 17: abar_t = f(t) / f(0), f(t) = cos^2((t / T + s) / (1 + s) pi / 2)."""
    f = lambda u: math.cos((u / T + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    return f(t) / f(0)


@pytest.mark.parametrize("t", [1, 2, 10, 300, 500, 999, 1000])
def test_linear_schedule_matches_the_closed_form(t):
    diffusion = Diffusion(DiffusionConfig(schedule="linear"))
    assert float(diffusion.alphas_cumprod[t - 1]) == pytest.approx(linear_abar(t), rel=1e-12)
    assert float(diffusion.abar(torch.tensor([t]))) == pytest.approx(linear_abar(t), rel=1e-6)   # float32


def test_linear_schedule_known_values():
    diffusion = Diffusion(DiffusionConfig(schedule="linear"))
    assert float(diffusion.betas[0]) == 1e-4 and float(diffusion.betas[-1]) == pytest.approx(2e-2, rel=1e-15)
    # DDPM's well-known end point: sqrt(abar_T) = 0.00635 for 1e-4 .. 0.02 over 1000 steps.
    assert math.sqrt(float(diffusion.alphas_cumprod[-1])) == pytest.approx(6.353e-3, rel=1e-3)


@pytest.mark.parametrize("t", [1, 100, 300, 500, 900, 990])
def test_cosine_schedule_matches_the_closed_form(t):
    """Below the 0.999 clamp on beta (reached only in the last steps) the product telescopes to f(t) / f(0)."""
    diffusion = Diffusion(DiffusionConfig(schedule="cosine"))
    assert float(diffusion.alphas_cumprod[t - 1]) == pytest.approx(cosine_abar(t), rel=1e-9)


def test_cosine_betas_are_clamped_at_0999_and_abar_stays_positive():
    diffusion = Diffusion(DiffusionConfig(schedule="cosine"))
    assert float(diffusion.betas.max()) == pytest.approx(0.999)
    assert float(diffusion.betas[-1]) == pytest.approx(0.999)       # f(T) = cos^2(pi / 2) = 0 would give beta = 1
    assert 0 < float(diffusion.alphas_cumprod[-1]) < 1e-6


def test_abar_uses_the_papers_one_based_t():
    """abar(1) is 1 - beta_1, not abar_2 (a shifted index is the bug this catches), and t = 0 is not a timestep."""
    diffusion = Diffusion(DiffusionConfig(schedule="linear"))
    assert float(diffusion.abar(torch.tensor([1]))) == pytest.approx(1 - 1e-4, rel=1e-7)
    assert float(diffusion.abar(torch.tensor([2]))) == pytest.approx(linear_abar(2), rel=1e-7)
    assert float(diffusion.abar(torch.tensor([1]))) != pytest.approx(linear_abar(2), rel=1e-7)


@pytest.mark.parametrize("schedule, t", [("linear", 50), ("linear", 700), ("cosine", 300)])
def test_q_sample_moments_over_many_draws(schedule, t):
    """x_t = sqrt(abar) x0 + sqrt(1 - abar) eps: mean and variance over 200k draws within 5 standard
    errors of the closed form, which excludes e.g. abar instead of sqrt(abar) (0.80 vs 0.89 at
    cosine t = 300) or swapped coefficients. Background pixels hold BACKGROUND exactly."""
    diffusion = Diffusion(DiffusionConfig(schedule=schedule))
    abar = cosine_abar(t) if schedule == "cosine" else linear_abar(t)
    torch.manual_seed(0)
    n, x0_value = 200_000, 0.6
    x0 = torch.full((n, 1, 1, 2), x0_value)
    mask = torch.zeros(n, 1, 1, 2)
    mask[..., 0] = 1                                                  # the second pixel is background
    x_t = diffusion.q_sample(x0, torch.full((n,), t), mask)
    fg, bg = x_t[..., 0].flatten().double(), x_t[..., 1]
    std = math.sqrt(1 - abar)
    assert float(fg.mean()) == pytest.approx(math.sqrt(abar) * x0_value, abs=5 * std / math.sqrt(n))
    # the variance of a sample variance of n normal draws is 2 sigma^4 / (n - 1)
    assert float(fg.var()) == pytest.approx(1 - abar, abs=5 * math.sqrt(2 / (n - 1)) * (1 - abar))
    assert torch.all(bg == BACKGROUND)


def test_q_sample_uses_the_given_noise_exactly():
    diffusion = Diffusion(DiffusionConfig(schedule="linear"))
    x0, noise = torch.full((1, 1, 1, 1), -0.25), torch.full((1, 1, 1, 1), 1.5)
    x_t = diffusion.q_sample(x0, torch.tensor([400]), torch.ones(1, 1, 1, 1), noise)
    abar = linear_abar(400)
    assert float(x_t) == pytest.approx(math.sqrt(abar) * -0.25 + math.sqrt(1 - abar) * 1.5, rel=1e-6)


def test_sample_t_is_uniform_on_one_to_T():
    diffusion = Diffusion(DiffusionConfig())
    n = 400_000
    t = diffusion.sample_t(n, torch.Generator().manual_seed(1))
    assert int(t.min()) == 1 and int(t.max()) == T
    # mean of U{1..T} is (T + 1) / 2, variance (T^2 - 1) / 12
    assert float(t.double().mean()) == pytest.approx((T + 1) / 2, abs=5 * math.sqrt((T ** 2 - 1) / 12 / n))
    counts = torch.bincount(t, minlength=T + 1)
    assert int(counts[0]) == 0
    # every decile of {1..T} holds a tenth of the draws (binomial, 5 sigma)
    deciles = counts[1:].reshape(10, -1).sum(dim=1).double() / n
    assert torch.all((deciles - 0.1).abs() < 5 * math.sqrt(0.1 * 0.9 / n))


def test_low_t_fraction_mixes_a_low_range_into_the_draws():
    """t ~ U{1..T} with probability 1 - f, U{1..low_t_max} with probability f: the density below
    low_t_max is f / low_t_max + (1 - f) / T per timestep, above it (1 - f) / T."""
    f, low, n = 0.5, 300, 400_000
    diffusion = Diffusion(DiffusionConfig(low_t_fraction=f, low_t_max=low))
    t = diffusion.sample_t(n, torch.Generator().manual_seed(2))
    assert int(t.min()) == 1 and int(t.max()) == T
    share_low = float((t <= low).double().mean())
    expected = f + (1 - f) * low / T
    assert share_low == pytest.approx(expected, abs=5 * math.sqrt(expected * (1 - expected) / n))
    # above low_t_max the draws are the uniform part alone: flat, (1 - f) / T per timestep
    counts = torch.bincount(t, minlength=T + 1)[low + 1:].double() / n
    assert float(counts.mean()) == pytest.approx((1 - f) / T, rel=0.01)


def test_low_t_fraction_zero_draws_what_the_paper_does():
    plain = Diffusion(DiffusionConfig()).sample_t(64, torch.Generator().manual_seed(3))
    mixed = Diffusion(DiffusionConfig(low_t_fraction=0.0, low_t_max=10)).sample_t(64, torch.Generator().manual_seed(3))
    assert torch.equal(plain, mixed)
