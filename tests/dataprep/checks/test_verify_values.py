"""dataprep.checks.verify's value checks, one bad value at a time, on a hand-made example whose every value
is known: a good example has no problem, and each damage gives exactly the problem that names it
and where (the end-to-end verify tests in test_verify.py damage real renders)."""
from __future__ import annotations

import numpy as np
import pytest

from dataprep.format.point_arrays import POINT_ARRAYS
from dataprep.format.schema import LAYERS, OBSERVATION_LAYERS
from dataprep.checks.verify import check_layers, check_points

H = W = 4
ROW, COL = 1, 2          # the damaged pixel (foreground); (0, 0) is background


def good_layers() -> dict[str, np.ndarray]:
    """A 4x4 example: foreground on rows 1-3 with unit normals, the front at 2.0 m and the back at
    2.3 m, premultiplied RGB; background values from the schema."""
    mask = np.zeros((H, W), np.float32)
    mask[1:, :] = 1
    layers = {layer.name: np.full((H, W, len(layer.channels)), layer.background, np.float32) for layer in LAYERS}
    fg = mask > 0
    layers["mask"][..., 0] = mask
    layers["albedo_front"][fg] = (0.8, 0.5, 0.2)
    layers["albedo_back"][fg] = (0.1, 0.2, 0.9)
    layers["normal_front"][fg] = (0.0, 0.6, -0.8)
    layers["normal_back"][fg] = (0.0, -0.6, 0.8)
    layers["depth_front"][fg] = 2.0
    layers["depth_back"][fg] = 2.3
    layers["rgb"][fg] = (0.4, 0.3, 0.2, 1.0)
    return layers


def test_the_hand_made_example_is_good():
    assert check_layers(good_layers(), resolution=H) == []
    assert {layer.name for layer in OBSERVATION_LAYERS} < set(good_layers())


@pytest.mark.parametrize("layer, channel, value, expected", [
    ("mask", 0, 0.5, "mask is not 0 or 1 at 1 pixels, first at (1, 2) (value 0.5)"),
    ("albedo_front", 1, 1.2, "albedo_front is outside [0, 1] where mask = 1 at 1 pixels, first at (1, 2)"),
    ("albedo_back", 2, -0.1, "albedo_back is outside [0, 1] where mask = 1 at 1 pixels, first at (1, 2)"),
    ("normal_back", 2, 0.4, "normal_back is not unit length where mask = 1 at 1 pixels, first at (1, 2) (|n| = 0.7211)"),
    ("depth_front", 0, 0.0, "depth_front is not > 0 where mask = 1 at 1 pixels, first at (1, 2) (value 0)"),
    ("depth_front", 0, 2.5, "depth_back < depth_front where mask = 1 at 1 pixels, first at (1, 2) (front 2.5, back 2.3)"),
    ("rgb", 3, 1.5, "rgb.A is outside [0, 1] at 1 pixels, first at (1, 2) (value 1.5)"),
    ("rgb", 0, -0.01, "rgb is negative at 1 pixels, first at (1, 2)"),
    ("depth_back", 0, np.nan, "depth_back is not finite at 1 pixels, first at (1, 2)"),
])
def test_each_bad_value_is_named_with_its_pixel(layer, channel, value, expected):
    layers = good_layers()
    layers[layer][ROW, COL, channel] = value
    # exactly one problem: e.g. a mask of 0.5 is neither foreground nor background, so no value check repeats it
    assert check_layers(layers, resolution=H) == [expected]


def test_background_must_hold_the_schema_value_and_rgb_be_premultiplied():
    layers = good_layers()
    layers["depth_back"][0, 0, 0] = 3.0
    assert check_layers(layers) == ["depth_back is not background (0) where mask = 0 at 1 pixels, first at (0, 0)"]
    layers = good_layers()
    layers["rgb"][0, 1, :3] = 0.2                           # colour where alpha is 0
    assert check_layers(layers) == ["rgb is not premultiplied: non-zero where rgb.A = 0 at 1 pixels, first at (0, 1)"]


def test_wrong_resolution_missing_layer_and_mismatched_sizes():
    assert check_layers(good_layers(), resolution=8) == ["resolution 4x4, the job's image.resolution is 8"]
    layers = good_layers()
    del layers["normal_back"]
    assert check_layers(layers) == ["EXR lacks layers ['normal_back']"]
    layers = good_layers()
    layers["albedo_back"] = layers["albedo_back"][:2]
    assert check_layers(layers)[0].startswith("layers differ in size")


SETTINGS = {"surface": 4, "near_per_sigma": 2, "sigmas_m": [0.01, 0.05], "uniform": 2}   # Ns = 4, Nn = 6


def good_points() -> dict[str, np.ndarray]:
    ns, nn = 4, 6
    normals = np.tile([0.0, 0.6, -0.8], (ns, 1))
    return {"surface_xyz": np.zeros((ns, 3)), "surface_normal": normals, "surface_albedo": np.full((ns, 3), 0.5),
            "near_xyz": np.zeros((nn, 3)), "near_inside": np.array([0, 1, 0, 1, 1, 0]),
            "near_albedo": np.full((nn, 3), 0.25), "near_kind": np.array([0, 0, 1, 1, 2, 2])}


def typed(points: dict) -> dict:
    dtypes = {name: dtype for name, dtype, _, _ in POINT_ARRAYS}
    return {name: np.asarray(array, dtypes.get(name, array.dtype)) for name, array in points.items()}


def test_good_points_pass():
    assert check_points(typed(good_points()), SETTINGS) == ([], [])


@pytest.mark.parametrize("damage, expected", [
    (lambda p: p["surface_normal"].__setitem__((2, 2), 0.0), "npz surface_normal is not unit length in 1 rows (first 2)"),
    (lambda p: p["surface_albedo"].__setitem__((0, 0), 1.5), "npz surface_albedo is outside [0, 1]"),
    (lambda p: p["near_albedo"].__setitem__((5, 1), -0.2), "npz near_albedo is outside [0, 1]"),
    (lambda p: p["near_inside"].__setitem__(3, 2), "npz near_inside is not 0 or 1 in 1 rows"),
    (lambda p: p["near_kind"].__setitem__(0, 3), "npz near_kind exceeds 2 (len(sigmas_m))"),
    (lambda p: p["near_xyz"].__setitem__((1, 0), np.inf), "npz near_xyz is not finite in 1 rows"),
    (lambda p: p.__setitem__("near_albedo", p["near_albedo"][:5]), "npz near_albedo has 5 rows, other Nn arrays have 6"),
    (lambda p: p.pop("near_kind"), "npz lacks arrays ['near_kind']"),
])
def test_each_bad_point_array_is_named(damage, expected):
    points = typed(good_points())
    damage(points)
    problems, _ = check_points(points, SETTINGS)
    assert problems == [expected]


def test_point_counts_dtypes_and_extra_arrays():
    points = typed(good_points())
    assert check_points(points, {**SETTINGS, "surface": 5})[0] == ["npz has 4 Ns points, the job's [points] asks for 5"]
    points["near_inside"] = points["near_inside"].astype(np.int64)
    assert check_points(points, SETTINGS)[0] == ["npz near_inside is int64, expected uint8"]
    points = typed({**good_points(), "colour": np.zeros(3)})
    assert check_points(points, SETTINGS) == ([], ["npz has arrays not in POINT_ARRAYS: ['colour']"])
