"""Front/back geometry maps against closed-form geometry (spheres, boxes, two spheres in a row)."""
import numpy as np
import pytest
import trimesh

from conftest import coloured_scan, flat_box, ray_sphere, sphere
from dataprep.render.cameras import Camera, look_at, orbit_pose, orthographic, perspective
from dataprep.render.observe import observe
from dataprep.render.scene import build_scene

RADIUS = 0.5
# Icosphere (subdivision 5) vertices lie on the sphere; its flat faces sit inside it by at most
# the sagitta r (1 - cos(theta / 2)) for an edge angle theta ~ 0.02 rad: ~2.5e-5 r. We allow 1e-3.
TESSELLATION = 1e-3 * RADIUS


def _maps(scan, camera):
    return observe(build_scene(scan, camera), camera)


@pytest.fixture(params=["perspective", "orthographic"])
def camera(request):
    pose = orbit_pose(yaw_deg=37.0, pitch_deg=12.0, distance=3.0, roll_deg=5.0)
    if request.param == "perspective":
        return perspective(64, 48, 30.0, pose)
    return orthographic(64, 48, 1.4, pose)


def test_sphere_depth_normals_and_mask_match_closed_form(camera):
    centre = np.array([0.1, -0.05, 0.08])
    maps = _maps(coloured_scan(sphere(RADIUS, centre), 0.5), camera)
    origins, directions = camera.pixel_rays()
    t_near, t_far, disc = ray_sphere(origins, directions, centre, RADIUS)
    # Distance from the pixel's line to the centre: the analytic silhouette.
    line_distance = np.sqrt(np.maximum(RADIUS ** 2 - np.nan_to_num(disc, nan=-1.0), 0))
    line_distance = np.where(np.isnan(disc) | (disc < 0), np.inf, line_distance)
    oc = origins - centre
    closest = np.linalg.norm(oc - (oc * directions).sum(1, keepdims=True) * directions, axis=1)
    mask = maps["mask"].ravel() > 0
    assert mask[closest < RADIUS - TESSELLATION].all()
    assert not mask[closest > RADIUS + TESSELLATION].any()

    # Away from grazing rays (|cos incidence| > 0.3) depth and normals are exact up to tessellation.
    inner = mask & (closest < RADIUS * np.sqrt(1 - 0.3 ** 2))
    for side, t in (("front", t_near), ("back", t_far)):
        points = origins + directions * t[:, None]
        expected_z = camera.world_to_camera(points)[:, 2]
        got_z = maps[f"depth_{side}"].reshape(-1)
        cos = np.sqrt(np.maximum(disc, 0)) / RADIUS
        assert np.abs(got_z - expected_z)[inner].max() < TESSELLATION / 0.3 + 1e-5
        expected_n = camera.world_to_camera(points - centre + camera.centre) / RADIUS  # rotate only
        got_n = maps[f"normal_{side}"].reshape(-1, 3)
        angle = np.degrees(np.arccos(np.clip((got_n * expected_n).sum(1), -1, 1)))
        assert angle[inner].max() < 1.0, side
        assert np.all(cos[inner] > 0.29)


def test_back_normals_point_away_from_camera_and_front_toward(camera):
    maps = _maps(coloured_scan(sphere(RADIUS), 0.5), camera)
    _, directions = camera.pixel_rays()
    d_cam = directions @ camera.cam_to_world[:3, :3]
    mask = maps["mask"].ravel() > 0
    front = (maps["normal_front"].reshape(-1, 3) * d_cam).sum(1)
    back = (maps["normal_back"].reshape(-1, 3) * d_cam).sum(1)
    assert (back[mask] > 0).all() and (front[mask] < 0).all()


def test_box_faces_have_flat_normals_and_planar_depth():
    # Camera on +Z looking down -Z at an axis-aligned box: front face z = +0.3, back face z = -0.3.
    camera = perspective(48, 48, 40.0, look_at((0, 0, 3.0), (0, 0, 0)))
    maps = _maps(coloured_scan(flat_box((0.8, 0.6, 0.6)), 0.7), camera)
    origins, directions = camera.pixel_rays()
    mask = maps["mask"].ravel() > 0
    # Front face: ray z reaches 0.3; depth along the optical axis is 3 - 0.3 exactly.
    t_front = (0.3 - origins[:, 2]) / directions[:, 2]
    hit = origins + directions * t_front[:, None]
    on_front_face = (np.abs(hit[:, 0]) < 0.39) & (np.abs(hit[:, 1]) < 0.29)
    assert mask[on_front_face].all()
    np.testing.assert_allclose(maps["depth_front"].ravel()[on_front_face], 2.7, atol=1e-5)
    np.testing.assert_allclose(maps["normal_front"].reshape(-1, 3)[on_front_face] - [0, 0, -1], 0, atol=1e-3)
    # Back face z = -0.3 (where the ray's line reaches it inside the face): depth 3.3, normal +z.
    t_back = (-0.3 - origins[:, 2]) / directions[:, 2]
    hit_b = origins + directions * t_back[:, None]
    on_back_face = on_front_face & (np.abs(hit_b[:, 0]) < 0.39) & (np.abs(hit_b[:, 1]) < 0.29)
    np.testing.assert_allclose(maps["depth_back"].ravel()[on_back_face], 3.3, atol=1e-5)
    np.testing.assert_allclose(maps["normal_back"].reshape(-1, 3)[on_back_face] - [0, 0, 1], 0, atol=1e-3)


def test_back_map_holds_the_farthest_of_two_spheres_not_the_second_hit():
    near, far = np.array([0, 0, 0.6]), np.array([0, 0, -0.6])
    mesh = trimesh.util.concatenate([sphere(0.3, near), sphere(0.3, far)])
    colours = np.where(mesh.vertices[:, 2:3] > 0, [0.9, 0.1, 0.1], [0.1, 0.1, 0.9])
    camera = perspective(32, 32, 20.0, look_at((0, 0, 4.0), (0, 0, 0)))
    maps = _maps(coloured_scan(mesh, colours), camera)
    c = (15, 15)  # a pixel next to the optical axis: its line crosses both spheres
    origin, direction = (a[15 * 32 + 15][None] for a in camera.pixel_rays())
    first, _, _ = ray_sphere(origin, direction, near, 0.3)
    _, last, _ = ray_sphere(origin, direction, far, 0.3)
    second, _, _ = ray_sphere(origin, direction, far, 0.3)
    z = lambda t: camera.world_to_camera(origin + direction * t[:, None])[0, 2]  # noqa: E731
    assert maps["depth_front"][c][0] == pytest.approx(z(first), abs=1e-4)
    assert maps["depth_back"][c][0] == pytest.approx(z(last), abs=1e-4)
    assert abs(maps["depth_back"][c][0] - z(second)) > 0.5  # the second hit is far from the last
    np.testing.assert_allclose(maps["albedo_front"][c], [0.9, 0.1, 0.1], atol=1e-6)
    np.testing.assert_allclose(maps["albedo_back"][c], [0.1, 0.1, 0.9], atol=1e-6)


def test_silhouette_pixels_are_never_blends():
    # Constant albedo 0.25 and a sphere whose depth lies in [3 - r, 3 + r]: a blend with the
    # zero background would give an albedo strictly between 0 and 0.25 or depth below 2.5.
    camera = perspective(40, 40, 25.0, orbit_pose(20, 5, 3.0))
    maps = _maps(coloured_scan(sphere(RADIUS, (0.05, 0, 0)), 0.25), camera)
    mask = maps["mask"][..., 0]
    assert set(np.unique(mask)) == {0.0, 1.0}
    on = mask > 0
    np.testing.assert_allclose(maps["albedo_front"][on], 0.25, atol=1e-6)  # float32 interpolation
    for side in ("front", "back"):
        assert (maps[f"depth_{side}"][on] > 3.0 - RADIUS - 0.05).all()
        assert (maps[f"depth_{side}"][on] < 3.0 + RADIUS + 0.05).all()
        np.testing.assert_allclose(np.linalg.norm(maps[f"normal_{side}"][on], axis=1), 1.0, atol=1e-6)
        for layer in ("albedo", "normal", "depth"):
            assert (maps[f"{layer}_{side}"][~on] == 0).all()


@pytest.mark.parametrize("model", ["perspective", "orthographic"])
def test_depth_unprojects_onto_the_mesh_after_a_json_round_trip(model):
    mesh = sphere(RADIUS, (0.05, 0.1, -0.02), subdivisions=4)
    pose = orbit_pose(-63.0, -20.0, 2.5, roll_deg=-8.0)
    camera = perspective(40, 30, 35.0, pose) if model == "perspective" else orthographic(40, 30, 1.3, pose)
    maps = _maps(coloured_scan(mesh, 0.5), camera)
    stored = Camera.from_json(camera.to_json())
    mask = maps["mask"].ravel() > 0
    for side in ("front", "back"):
        points = stored.unproject_depth(maps[f"depth_{side}"][..., 0])[mask]
        _, distance, _ = trimesh.proximity.closest_point(mesh, points)
        assert distance.max() < 1e-4, side
