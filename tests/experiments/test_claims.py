"""The figures the ambiguity claims are judged by (experiments/claims.py), on a hand-made
results.json whose answers are known by construction, and the targets they are checked against.
(The gains themselves are tested on hand-made people in tests/experiments/test_gains.py.)"""
from __future__ import annotations

import pytest

from experiments import claims


def _sample(colour, shape, mode):
    entry = {"lambda": {"colour": colour, "shape": shape}, "mode": mode}
    return {"generated": entry, "surface": entry}


def _gains(depth, normals, colour):
    return {"person": {"depth": {"100": depth}, "normals": {"100": normals}, "colour": {"100": colour}}}


def _coverage(min_colour, min_shape):
    return {"min_colour_side": min_colour, "min_shape_side": min_shape}


RESULTS = {
    "diffusion": {"a": {"samples": [_sample(0.0, 1.0, "pack_blue"), _sample(0.1, 0.0, "plain_blue"),
                                    _sample(0.9, 0.5, None)]},
                  "b": {"samples": [_sample(1.2, 1.0, "pack_red"), _sample(0.5, 0.0, None)]}},
    "deterministic": {"a": {"generated": {"lambda": {"colour": 0.6, "shape": 0.45}},
                            "surface": {"lambda": {"colour": 0.5, "shape": 0.9}}},
                      "b": {"generated": {"lambda": {"colour": 0.45, "shape": 0.5}},
                            "surface": {"lambda": {"colour": 0.3, "shape": 0.5}}}},
    "summary": {"generated": {"variance": {"all": {"front": 0.01, "back": 0.2}}},
                "surface": {"variance": {"all": {"front": 0.02, "back": 0.1}}}},
    "per_input": {"generated": _coverage(0.3, 0.4), "surface": _coverage(0.2, 0.1)},
    "gains": {"generated": _gains(0.81, 0.05, 0.92), "surface": _gains(0.6, 0.55, 0.7)},
    "strategies": {"speedup_final_only_vs_every_step": 12.0, "final only": {"back_albedo_rmse_nearest_mode": 0.10},
                   "every step": {"back_albedo_rmse_nearest_mode": 0.08}},
}


def test_figures_by_hand():
    assert claims.figures(RESULTS) == pytest.approx({
        "gain_generated_depth": 0.81, "gain_generated_normals": 0.05, "gain_generated_colour": 0.92,
        "gain_surface_depth": 0.6, "gain_surface_normals": 0.55, "gain_surface_colour": 0.7,
        "surface_min_side_colour": 0.2, "surface_min_side_shape": 0.1, "surface_valid": 3 / 5,
        "surface_variance_ratio": 5.0,
        "surface_deterministic_offset_colour": 0.2, "surface_deterministic_offset_shape": 0.4,
        "generated_min_side_colour": 0.3, "generated_min_side_shape": 0.4, "generated_valid": 3 / 5,
        "generated_variance_ratio": 20.0,
        "generated_deterministic_offset_colour": 0.1, "generated_deterministic_offset_shape": 0.05,
        "generated_near_blue": 2 / 5, "generated_near_red": 2 / 5,      # 0.0, 0.1 | 0.9, 1.2 | 0.5
        "speedup_final_only": 12.0, "final_minus_every_back_albedo_rmse": 0.02})


def test_target_misses_name_each_figure_with_its_value():
    misses = claims.target_misses(claims.figures(RESULTS))
    assert "gain_generated_depth = 0.810 (target >= 0.8)" not in " ".join(misses)
    assert "surface_min_side_shape = 0.100 (target >= 0.25)" in misses
    assert "surface_deterministic_offset_shape = 0.400 (target <= 0.25)" in misses
    assert "surface_variance_ratio = 5.000 (target >= 10.0)" in misses
    assert len(misses) == 6   # both valid fractions, surface colour and shape coverage, det. shape, ratio
