"""DDIM: an oracle denoiser recovers x0 exactly for any step count (which alone cannot see the
update's arithmetic); a deliberately wrong denoiser against a hand-written DDIM step; the eta > 0
noise against its closed-form sigma; strategies; seeds."""
import math

import pytest
import torch

from model.config import DiffusionConfig
from model.diffusion import Diffusion
from model.normalise import BACKGROUND
from model.samplers import FINAL_ONLY, ddim_sample, ddim_timesteps, guided, initial_noise, render_plan
from tests.model.test_diffusion import linear_abar   # the closed form, written once


@pytest.mark.parametrize("steps", [1, 2, 7, 100, 1000])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_oracle_denoiser_recovers_x0_exactly(steps, eta):
    diffusion = Diffusion(DiffusionConfig())
    torch.manual_seed(0)
    x0 = torch.rand(2, 14, 8, 8) * 2 - 1
    mask = torch.zeros(2, 1, 8, 8)
    mask[:, :, 2:6, 1:7] = 1
    x0 = torch.where(mask > 0, x0, torch.full_like(x0, BACKGROUND))
    x_T, generators = initial_noise(x0.shape[1:], [1, 2])
    out = ddim_sample(lambda x, t, render: x0, x_T, mask, diffusion, steps, eta, generators)
    torch.testing.assert_close(out, x0, rtol=0, atol=0)


def test_clipping_rederives_epsilon_from_the_clipped_x0():
    # With a denoiser that overshoots, the final x equals the clipped prediction, which only holds
    # if epsilon was re-derived from the clipped x0 at every step.
    diffusion = Diffusion(DiffusionConfig())
    x_T, _ = initial_noise((3, 4, 4), [5])
    mask = torch.ones(1, 1, 4, 4)
    out = ddim_sample(lambda x, t, render: torch.full_like(x, 3.0), x_T, mask, diffusion, 10)
    assert torch.all(out == 1.0)


def test_timesteps_and_render_plans():
    assert ddim_timesteps(1000, 1) == [1]
    ts = ddim_timesteps(1000, 100)
    assert len(ts) == 100 and ts[0] == 1000 and ts[-1] == 1 and ts == sorted(ts, reverse=True)
    assert render_plan(5, FINAL_ONLY) == [False] * 5
    assert render_plan(5, 1) == [True] * 5
    assert render_plan(7, 3) == [True, False, False, True, False, False, True]


def test_each_samples_noise_depends_only_on_its_seed():
    a, _ = initial_noise((2, 3, 3), [10, 11, 12])
    b, _ = initial_noise((2, 3, 3), [12])
    torch.testing.assert_close(a[2], b[0])


def test_guidance_formula():
    cond, uncond = torch.tensor([1.0]), torch.tensor([0.5])
    assert guided(cond, uncond, 1.0) == cond and guided(cond, uncond, 0.0) == uncond
    assert guided(cond, uncond, 3.0) == torch.tensor([2.0])


# --- the DDIM update against a hand-written step (the oracle tests above cannot see its arithmetic) ----------------

def hand_ddim(x_T: float, a: float, abars: list[float], eps_from_clipped: bool = True) -> list[float]:
    """DDIM with eta = 0 (Song et al. eq. 12) for one pixel and the linear denoiser x0 = clip(a x_t), in
    plain floats: eps = (x - sqrt(abar) x0) / sqrt(1 - abar), x' = sqrt(abar') x0 + sqrt(1 - abar') eps.
    abars: abar at each visited t, then 1.0 after the last step. Returns x after every step."""
    x, out = x_T, []
    for abar, abar_prev in zip(abars[:-1], abars[1:]):
        x0 = min(1.0, max(-1.0, a * x))
        eps = (x - math.sqrt(abar) * (x0 if eps_from_clipped else a * x)) / math.sqrt(1 - abar)
        x = math.sqrt(abar_prev) * x0 + math.sqrt(1 - abar_prev) * eps
        out.append(x)
    return out


@pytest.mark.parametrize("a", [0.3, 3.0])
def test_ddim_step_matches_a_hand_computed_update_with_a_wrong_denoiser(a):
    """A denoiser that is deliberately wrong (x0 = a x_t, depending on x_t so that every step's
    arithmetic reaches the output) against the update written out by hand with closed-form abar
    values. With a = 3 the prediction overshoots [-1, 1] and is clipped, and epsilon must come from
    the clipped x0. Controls, each failing the same comparison on every pixel: abar indexed one step
    off (abar_{t+1} for abar_t), and (a = 3, on the pixels clipped at the first step) epsilon from the
    unclipped prediction."""
    diffusion = Diffusion(DiffusionConfig())
    assert ddim_timesteps(1000, 3) == [1000, 500, 1]
    x_T, _ = initial_noise((1, 2, 3), [3])
    mask = torch.ones(1, 1, 2, 3)
    seen = []
    ddim_sample(lambda x, t, render: a * x, x_T, mask, diffusion, 3, callback=lambda s: seen.append(s["x"]))
    abars = [linear_abar(1000), linear_abar(500), linear_abar(1), 1.0]
    shifted = [linear_abar(999), linear_abar(499), linear_abar(2), 1.0]   # abar_{t+1} for abar_t
    clipped = 0
    for pixel in range(6):
        start = float(x_T.flatten()[pixel])
        got = [float(step.flatten()[pixel]) for step in seen]
        assert got == pytest.approx(hand_ddim(start, a, abars), rel=1e-5, abs=1e-6)
        assert got != pytest.approx(hand_ddim(start, a, shifted), rel=1e-5, abs=1e-6)
        if abs(a * start) > 1:   # clipped at the first step, where epsilon still matters
            assert got != pytest.approx(hand_ddim(start, a, abars, eps_from_clipped=False), rel=1e-5, abs=1e-6)
            clipped += 1
    assert clipped >= (2 if a > 1 else 0)


def test_ddim_eta_noise_has_the_closed_form_sigma():
    """eta = 1: two runs from the same x_T with different per-sample generators differ after the first
    step by sigma (z1 - z2), so their difference has variance 2 sigma^2 with
    sigma = eta sqrt((1 - abar') / (1 - abar)) sqrt(1 - abar / abar') (Song et al. eq. 16), over 100k
    pixels (5 standard errors). eta = 0 is deterministic: no difference at all."""
    diffusion = Diffusion(DiffusionConfig())
    x0 = torch.zeros(1, 1, 100, 1000)
    mask = torch.ones(1, 1, 100, 1000)
    x_T = diffusion.q_sample(x0, torch.tensor([1000]), mask, torch.randn(x0.shape, generator=torch.Generator().manual_seed(0)))
    abar, abar_prev = linear_abar(1000), linear_abar(500)
    sigma = math.sqrt((1 - abar_prev) / (1 - abar)) * math.sqrt(1 - abar / abar_prev)
    for eta in (1.0, 0.0):
        firsts = []
        for seed in (1, 2):
            steps = []
            ddim_sample(lambda x, t, render: torch.zeros_like(x), x_T, mask, diffusion, 3, eta,
                        [torch.Generator().manual_seed(seed)], callback=lambda s: steps.append(s["x"]))
            firsts.append(steps[0])
        difference = (firsts[0] - firsts[1]).double().flatten()
        n = difference.numel()
        expected = 2 * (eta * sigma) ** 2
        assert float(difference.var()) == pytest.approx(expected, abs=5 * math.sqrt(2 / (n - 1)) * expected + 1e-12)
    assert sigma > 0.5   # the case is not trivial: t 1000 -> 500 in the linear schedule
