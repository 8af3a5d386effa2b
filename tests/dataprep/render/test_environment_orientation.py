"""Which way the sky points and which way rotation_deg turns it (docs/format.md, "Shaded RGB and
exposure"), rendered (issue 13, item 5): an equirectangular map that is black but for one bright
spot lights a white diffuse ball seen from the front (camera on +Z), and the lit side of the ball
in the shaded image says where the spot is. The map's convention, stated here by hand: row 0 is
+Y; the centre column looks toward +Z, a quarter of the width toward +X, three quarters toward -X
(Mitsuba's envmap); positive rotation_deg turns the sky counter-clockwise seen from above (+Z goes
to +X at 90). A mirrored or a 90-degree-turned sky lights another side and fails."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import coloured_scan, sphere
from dataprep.render.cameras import orbit_pose, perspective
from dataprep.inputs.hdri import Environment
from dataprep.render.scene import build_scene
from dataprep.render.shade import shade

W, H = 128, 64                  # equirectangular map
SIZE = 48                       # image


def spot_sky(column: float, row: float) -> Environment:
    radiance = np.full((H, W, 3), 1e-3, np.float32)
    r, c = int(row * H), int(column * W) % W
    radiance[max(0, r - 1):r + 2, [(c - 1) % W, c, (c + 1) % W]] = 500.0
    return Environment("spot", Path("spot.exr"), radiance, mean_luminance=1.0)


def lit_side(environment: Environment, rotation_deg: float) -> np.ndarray:
    """(right, up) of the brightness-weighted centroid of the ball's image, in pixels from its centre."""
    camera = perspective(SIZE, SIZE, 30.0, orbit_pose(0.0, 0.0, 3.0))
    rs = build_scene(coloured_scan(sphere(0.5), 0.8), camera, environment)
    rs.set_environment(rotation_deg, 1.0)
    rgba = shade(rs, camera, spp=64, seed=1)
    brightness = rgba[..., :3].mean(-1)
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    centre = (SIZE - 1) / 2
    total = brightness.sum()
    assert total > 0
    return np.array([(brightness * (cols - centre)).sum() / total, -(brightness * (rows - centre)).sum() / total])


# (spot column, spot row) as fractions of the map, rotation, the lit side: "right", "left", "up", "centre"
CASES = [
    ((0.25, 0.5), 0.0, "right"),       # a quarter of the width looks toward +X: the ball's right from the front
    ((0.75, 0.5), 0.0, "left"),        # three quarters: -X (a mirrored sky would swap these two)
    ((0.5, 0.5), 0.0, "centre"),       # the centre column: +Z, behind the camera, facing the ball
    ((0.5, 0.5), 90.0, "right"),       # +Z turned counter-clockwise from above by 90 degrees: +X
    ((0.5, 0.5), -90.0, "left"),
    ((0.25, 0.5), -90.0, "centre"),    # +X turned back by 90 degrees: +Z
    ((0.5, 0.15), 0.0, "up"),          # near row 0: +Y
]


@pytest.mark.parametrize("spot, rotation, side", CASES)
def test_the_spot_lights_the_documented_side(spot, rotation, side):
    right, up = lit_side(spot_sky(*spot), rotation)
    shift = 2.0      # pixels; the ball's image radius is ~15 px and a side light moves the centroid ~9 px
    expected = {"right": (right > shift and abs(up) < 1.0), "left": (right < -shift and abs(up) < 1.0),
                "up": (up > shift and abs(right) < 1.0), "centre": (abs(right) < 1.0 and abs(up) < 1.0)}
    assert expected[side], (spot, rotation, side, right, up)
