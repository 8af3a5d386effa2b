"""experiments/modes.py on hand-made observation sets whose answers are known by construction."""
from __future__ import annotations

import numpy as np
import pytest

from experiments import modes
from model.normalise import ALBEDO, DEPTHS, NORMALS

H = W = 4


def _modes():
    """Four 4x4 observation sets: the back albedo is -0.6 (blue) or +0.6 (red) on the left half,
    the back depth 0 (plain) or -0.2 (pack) on the top-right pixel; everything else agrees."""
    out = {}
    for name in modes.MODES:
        shape, colour = name.split("_")
        x = np.zeros((H, W, 14), np.float32)
        x[:, :2, ALBEDO[1]] = -0.6 if colour == "blue" else 0.6
        x[0, 3, DEPTHS[1]] = -0.2 if shape == "pack" else 0.0
        out[name] = x
    return out


def test_coordinates_are_zero_one_and_half_at_modes_and_mean():
    truth, mask = _modes(), np.ones((H, W), bool)
    assert modes.factor_region(truth, mask, "colour").sum() == 8
    assert modes.factor_region(truth, mask, "shape").sum() == 1
    for name, x in truth.items():
        coords = {f: modes.coordinate(x, truth, mask, f) for f in modes.FACTORS}
        assert coords == pytest.approx({"colour": float("red" in name), "shape": float("pack" in name)})
        assert modes.classify(coords) == name
    mean = np.mean(list(truth.values()), axis=0)
    coords = {f: modes.coordinate(mean, truth, mask, f) for f in modes.FACTORS}
    assert coords == pytest.approx({"colour": 0.5, "shape": 0.5})
    assert modes.classify(coords) is None


def test_coordinate_of_a_partial_move_and_the_tolerance_edges():
    truth, mask = _modes(), np.ones((H, W), bool)
    x = truth["plain_blue"].copy()
    x[:, :2, ALBEDO[1]] = -0.6 + 0.3 * 1.2    # 30 % of the way from blue (-0.6) to red (+0.6)
    assert modes.coordinate(x, truth, mask, "colour") == pytest.approx(0.3)
    assert modes.classify({"colour": 0.25, "shape": 1.25}) == "pack_blue"
    assert modes.classify({"colour": 0.26, "shape": 0.0}) is None
    assert modes.classify({"colour": 1.0, "shape": -0.26}) is None   # beyond a mode is no mode either


def test_distances_and_variance_ratio_by_hand():
    truth, mask = _modes(), np.ones((H, W), bool)
    d = modes.distances(truth["pack_red"], truth, mask)
    assert d["nearest"] == "pack_red" and d["nearest_rmse"] == 0.0
    # To the mean: albedo off by 0.6 on 8 pixels x 3 channels, depth off by 0.1 on 1 pixel, out
    # of 16 pixels x 7 back channels.
    assert d["mean_rmse"] == pytest.approx(np.sqrt((8 * 3 * 0.36 + 0.01) / (16 * 7)))
    samples = np.zeros((2, H, W, 14), np.float32)
    samples[0, ..., NORMALS[0]], samples[1, ..., NORMALS[0]] = 0.1, -0.1     # front normals: variance 0.01
    samples[0, ..., NORMALS[1]], samples[1, ..., NORMALS[1]] = 0.3, -0.3     # back normals: variance 0.09
    ratio = modes.variance_ratio(samples, mask)
    assert ratio["normal"]["front"] == pytest.approx(0.01) and ratio["normal"]["back"] == pytest.approx(0.09)
    assert ratio["normal"]["ratio"] == pytest.approx(9.0)
    assert ratio["all"]["ratio"] == pytest.approx(9.0)       # same channel counts front and back


def test_modes_that_never_differ_are_refused():
    truth = {name: np.zeros((H, W, 14), np.float32) for name in modes.MODES}
    with pytest.raises(ValueError, match="do not differ in colour"):
        modes.coordinate(truth["plain_blue"], truth, np.ones((H, W), bool), "colour")


def test_best_of_n_uses_the_first_n_samples():
    values = [3.0, 1.0, 5.0, 0.5]
    assert modes.best_of_n(values, 1, higher_is_better=False) == 3.0
    assert modes.best_of_n(values, 3, higher_is_better=False) == 1.0
    assert modes.best_of_n(values, 3, higher_is_better=True) == 5.0
    with pytest.raises(ValueError):
        modes.best_of_n(values, 5, higher_is_better=True)
