"""DDIM: an oracle denoiser recovers x0 exactly for any step count; strategies; seeds."""
import pytest
import torch

from model.config import DiffusionConfig
from model.diffusion import Diffusion
from model.normalise import BACKGROUND
from model.samplers import FINAL_ONLY, ddim_sample, ddim_timesteps, guided, initial_noise, render_plan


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
