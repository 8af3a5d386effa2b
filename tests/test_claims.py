"""The figures the CI ambiguity test asserts on (experiments/claims.py) and the x_t-response probe
(experiments.ambiguity.xt_response), on hand-made inputs whose answers are known by construction."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from experiments import ambiguity, claims
from model.config import tiny
from model.diffusion import Diffusion
from model.sample import Conditioning
from tests.test_modes import H, W, _modes


def test_figures_by_hand():
    def sample(colour):
        return {"generated": {"lambda": {"colour": colour}}, "surface": {"lambda": {"colour": 0.5}}}

    def det(mean, nearest, colour):
        return {"generated": {"mean_rmse": mean, "nearest_rmse": nearest, "lambda": {"colour": colour}}}

    results = {
        "diffusion": {"a": {"samples": [sample(v) for v in (0.0, 0.1, 0.9)]},
                      "b": {"samples": [sample(v) for v in (1.2, 0.5)]}},
        "deterministic": {"a": det(0.1, 0.3, 0.6), "b": det(0.2, 0.25, 0.45)},
        "summary": {"generated": {"variance": {"all": {"front": 0.01, "back": 0.2}}}},
        "xt_response": {"100": {"response": 0.8}, "500": {"response": 0.3}},
        "strategies": {"speedup_final_only_vs_every_step": 12.0, "final only": {"back_albedo_rmse_nearest_mode": 0.10},
                       "every step": {"back_albedo_rmse_nearest_mode": 0.08}},
    }
    assert claims.figures(results) == pytest.approx({
        "near_blue": 2 / 5, "near_red": 2 / 5, "minority_mode": 2 / 5, "in_between": 1 / 5,   # 0.0, 0.1 | 0.9, 1.2 | 0.5
        "xt_response_t100": 0.8, "xt_response_t500": 0.3,
        "deterministic_mean_minus_nearest_rmse": -0.05, "deterministic_colour_offset_from_mean": 0.1,
        "variance_ratio_back_front": 20.0, "speedup_final_only": 12.0, "final_minus_every_back_albedo_rmse": 0.02})


class StubModel:
    """features/generate with a fixed rule instead of networks: 'copy' returns the unbiased
    estimate x_t / sqrt(abar_t) of x0 (it reads x_t perfectly, up to noise), 'mean' returns the mean
    of the four modes (it ignores x_t, like the deterministic ablation), 'blue' always a blue back."""

    def __init__(self, rule: str, truth: dict, diffusion: Diffusion):
        self.rule, self.diffusion = rule, diffusion
        self.mean = torch.from_numpy(np.mean(list(truth.values()), axis=0)).permute(2, 0, 1)[None]
        self.blue = torch.from_numpy(truth["plain_blue"]).permute(2, 0, 1)[None]

    def features(self, x_t, image, t):
        return x_t, None, None

    def generate(self, x_t, t):
        if self.rule == "copy":
            return x_t / self.diffusion.abar(t).sqrt().view(-1, 1, 1, 1)
        return (self.mean if self.rule == "mean" else self.blue).expand_as(x_t)


@pytest.mark.parametrize("rule, expected, tolerance", [("copy", 1.0, 0.3), ("mean", 0.0, 1e-6), ("blue", 0.0, 1e-6)])
def test_xt_response_separates_a_reader_from_a_generator_that_ignores_x_t(rule, expected, tolerance):
    """'copy' has noise: on these 8 colour pixels one draw's coordinate has std 1 / (5.9 sqrt(abar_t)),
    0.085 for the response's 16 draws at t = 500, so 0.3 is 3.5 sigma and still far from 0."""
    truth = _modes()
    mask = np.ones((H, W), bool)
    cfg = tiny()
    cfg = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, schedule="cosine"))
    conds = {name: Conditioning(name, torch.zeros(1, 3, H, W), torch.ones(1, 1, H, W), torch.eye(3)[None],
                                torch.tensor([2.5]), torch.from_numpy(x).permute(2, 0, 1)[None])
             for name, x in truth.items()}
    model = StubModel(rule, truth, Diffusion(cfg.diffusion))
    rows = ambiguity.xt_response(model, cfg, conds, truth, mask, ambiguity.PRESETS["ci"])
    assert set(rows) == {str(t) for t in ambiguity.RESPONSE_STEPS}
    for row in rows.values():
        assert row["response"] == pytest.approx(expected, abs=tolerance), rows
        if rule == "blue":
            assert row["colour_given_blue"] == row["colour_given_red"] == pytest.approx(0.0, abs=1e-6)
