"""The camera conventions of docs/format.md ("Camera"), each against a hand statement of it: the sign
of yaw, pitch and roll, the handedness of the camera frame, and where an asymmetric marker lands in
a rendered image (issue 13, item 6). A reflection passes R R^T = I, and yaw 0 vs 180 looks alike
with a flipped sign, so each check below is one that a flipped sign or a mirrored axis fails."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from conftest import coloured_scan, sphere
from dataprep.render.cameras import orbit_pose, perspective
from dataprep.render.observe import observe
from dataprep.render.scene import build_scene

D = 3.0


def rotation_about_y(deg: float) -> np.ndarray:
    """Right-handed rotation about +Y: counter-clockwise seen from above (from +Y looking down)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def to_camera(pose: np.ndarray, point) -> np.ndarray:
    """World point -> OpenCV camera frame, from the definition cam_to_world = [R | centre]."""
    return pose[:3, :3].T @ (np.asarray(point, float) - pose[:3, 3])


def pixel(camera, point) -> tuple[float, float]:
    x, y, z = to_camera(camera.cam_to_world, point)
    K = camera.K
    return K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]


@pytest.mark.parametrize("yaw", [0.0, 37.0, 90.0, 180.0, -90.0])
@pytest.mark.parametrize("pitch", [0.0, 30.0, -20.0])
def test_yaw_is_counter_clockwise_from_above_and_pitch_raises(yaw, pitch):
    pose = orbit_pose(yaw, pitch, D)
    start = np.array([0.0, D * math.sin(math.radians(pitch)), D * math.cos(math.radians(pitch))])  # yaw 0: on +Z
    np.testing.assert_allclose(pose[:3, 3], rotation_about_y(yaw) @ start, atol=1e-12)
    assert np.sign(round(pose[1, 3], 9)) == np.sign(pitch)                       # positive pitch is above
    np.testing.assert_allclose(pose[:3, 2], -pose[:3, 3] / D, atol=1e-12)       # +z looks at the target


def test_named_yaws_put_the_camera_where_the_docs_say():
    np.testing.assert_allclose(orbit_pose(0, 0, D)[:3, 3], [0, 0, D], atol=1e-12)      # the person's front
    np.testing.assert_allclose(orbit_pose(90, 0, D)[:3, 3], [D, 0, 0], atol=1e-12)     # their left side
    np.testing.assert_allclose(orbit_pose(180, 0, D)[:3, 3], [0, 0, -D], atol=1e-12)   # their back


@pytest.mark.parametrize("yaw, pitch, roll", [(0, 0, 0), (37, 12, 5), (-120, -30, -15), (180, 60, 90)])
def test_the_camera_frame_is_right_handed_opencv(yaw, pitch, roll):
    R = orbit_pose(yaw, pitch, D, roll_deg=roll)[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(np.cross(R[:, 0], R[:, 1]), R[:, 2], atol=1e-12)   # x right, y down, z forward
    mirrored = R * np.array([-1.0, 1.0, 1.0])                                       # control: a reflection
    np.testing.assert_allclose(mirrored.T @ mirrored, np.eye(3), atol=1e-12)        # passes orthonormality...
    assert np.linalg.det(mirrored) == pytest.approx(-1.0)                           # ...not handedness


@pytest.mark.parametrize("yaw, left_hand_side", [(0, "right"), (180, "left")])
def test_the_persons_left_hand_appears_on_the_right_from_the_front(yaw, left_hand_side):
    """Canonical frame: the person faces +Z, their left hand on +X, +Y up. Seen from the front
    (yaw 0) their left hand is on the image's right, seen from behind on its left; up is row 0."""
    camera = perspective(64, 64, 30.0, orbit_pose(yaw, 0, D))
    u, v = pixel(camera, (0.3, 0, 0))
    assert (u > 31.5) == (left_hand_side == "right") and v == pytest.approx(31.5)
    u, v = pixel(camera, (0, 0.3, 0))
    assert v < 31.5 and u == pytest.approx(31.5)
    u, _ = pixel(perspective(64, 64, 30.0, orbit_pose(90, 0, D)), (0, 0, 0.3))
    assert u < 31.5                                   # from their left side, their front is on the image's left


def test_positive_roll_turns_the_image_counter_clockwise():
    """docs/format.md: positive roll turns the camera clockwise about its viewing direction (its x axis
    toward its +y), so what lay right of the centre moves up in the image (toward row 0)."""
    point = (0.3, 0, 0)
    upright = perspective(64, 64, 30.0, orbit_pose(0, 0, D))
    rolled = perspective(64, 64, 30.0, orbit_pose(0, 0, D, roll_deg=20.0))
    (u0, v0), (u1, v1) = pixel(upright, point), pixel(rolled, point)
    angle = math.degrees(math.atan2(-(v1 - 31.5), u1 - 31.5) - math.atan2(-(v0 - 31.5), u0 - 31.5))
    assert angle == pytest.approx(20.0, abs=1e-6)      # counter-clockwise on screen (v down, so -v is up)


def marker_scan():
    """A grey ball at the origin, a red one on +X (the person's left) and a blue one on +Y (up)."""
    parts = [(sphere(0.25), (0.5, 0.5, 0.5)), (sphere(0.1, (0.45, 0, 0)), (0.9, 0.05, 0.05)),
             (sphere(0.1, (0, 0.45, 0)), (0.05, 0.05, 0.9))]
    mesh = trimesh.util.concatenate([m for m, _ in parts])
    colours = np.concatenate([np.tile(c, (len(m.vertices), 1)) for m, c in parts])
    return coloured_scan(mesh, colours)


@pytest.mark.parametrize("yaw, pitch, roll", [(0, 0, 0), (180, 0, 0), (90, 20, 0), (30, -10, 25)])
def test_rendered_markers_land_where_the_hand_projection_puts_them(yaw, pitch, roll):
    camera = perspective(64, 64, 40.0, orbit_pose(yaw, pitch, D, roll_deg=roll))
    maps = observe(build_scene(marker_scan(), camera), camera)
    albedo, mask = maps["albedo_front"], maps["mask"][..., 0] > 0
    rows, cols = np.mgrid[0:64, 0:64]
    for centre, channel in (((0.45, 0, 0), 0), ((0, 0.45, 0), 2)):
        if to_camera(camera.cam_to_world, centre)[2] > D + 0.1:   # behind the grey ball from this side
            continue
        marker = mask & (albedo[..., channel] > 0.6)
        assert marker.sum() > 5, (yaw, pitch, roll, channel)
        u, v = pixel(camera, centre)
        assert abs(cols[marker].mean() - u) < 1.0 and abs(rows[marker].mean() - v) < 1.0, (channel, u, v)
