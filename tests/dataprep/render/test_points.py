"""3D point samples for the deterministic losses (dataprep.render.points), checked against analytic
oracles computed here: sphere geometry, |p| < r for inside, hemisphere colours, an independent
scipy bilinear lookup for textures, and ray parity to show why winding numbers are used."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from dataprep.render.cameras import orbit_pose, perspective
from dataprep.format.point_arrays import POINT_ARRAYS
from dataprep.render.points import PointSettings, sample_points, texture_lookup
from dataprep.inputs.scan import Scan

R = 0.5          # sphere radius, metres
MARGIN = 0.002   # labels are checked only farther than this from the analytic surface


def _sphere_scan(radius=R, centre=(0.0, 0.0, 0.0), subdivisions=4, colours=None, keep=None) -> Scan:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    vertices, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    if keep is not None:
        faces = faces[keep(vertices[faces].mean(axis=1))]
    if colours is None:
        colours = np.full((len(vertices), 3), 0.5, np.float32)
    return Scan("sphere", Path("sphere.ply"), vertices + np.asarray(centre), faces,
                vertex_colors=np.asarray(colours, np.float32))


def _camera(yaw=30.0, pitch=10.0, distance=3.0, target=(0.0, 0.0, 0.0), roll=0.0):
    return perspective(64, 64, 30.0, orbit_pose(yaw, pitch, distance, target=target, roll_deg=roll))


def _world(camera, points):
    return camera.camera_to_world(np.asarray(points, np.float64))


def _world_normals(camera, normals):
    return np.asarray(normals, np.float64) @ camera.cam_to_world[:3, :3].T


def _tessellation_gap(scan: Scan, centre=(0.0, 0.0, 0.0), radius=R) -> float:
    """How far inside the analytic sphere the mesh's faces reach (the face planes' distance)."""
    tri = scan.vertices[scan.faces] - np.asarray(centre)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return float(radius - np.abs((n * tri[:, 0]).sum(axis=1)).min())


def test_point_arrays_table_matches_output():
    scan, camera = _sphere_scan(), _camera()
    settings = PointSettings(surface=100, near_per_sigma=50, sigmas_m=(0.01, 0.02, 0.05), uniform=30)
    out = sample_points(scan, camera, settings, seed=0)
    assert [row[0] for row in POINT_ARRAYS] == list(out)
    ns, nn = 100, 3 * 50 + 30
    assert settings.near == nn
    for name, dtype, shape, meaning in POINT_ARRAYS:
        assert out[name].dtype == np.dtype(dtype), name
        assert out[name].shape == ({"Ns": ns, "Nn": nn}[shape[0]], *shape[1:]), name
        assert meaning
    assert np.array_equal(np.bincount(out["near_kind"]), [50, 50, 50, 30])
    assert np.array_equal(out["near_kind"], np.sort(out["near_kind"]))  # sigma 0 first, uniform last


def test_sphere_surface_points_normals_and_labels():
    scan, camera = _sphere_scan(), _camera()
    gap = _tessellation_gap(scan)
    assert gap < MARGIN / 2
    out = sample_points(scan, camera, PointSettings(), seed=1)

    p = _world(camera, out["surface_xyz"])
    radius = np.linalg.norm(p, axis=1)
    assert radius.max() <= R + 1e-5 and radius.min() >= R - gap - 1e-5
    n = _world_normals(camera, out["surface_normal"])
    assert np.allclose(np.linalg.norm(out["surface_normal"], axis=1), 1.0, atol=1e-5)
    cos = (n * p / radius[:, None]).sum(axis=1)
    assert np.degrees(np.arccos(np.clip(cos.min(), -1, 1))) < 2.0

    q = _world(camera, out["near_xyz"])
    dist = np.linalg.norm(q, axis=1)
    away = np.abs(dist - R) > MARGIN
    assert away.mean() > 0.8
    assert np.array_equal(out["near_inside"][away].astype(bool), dist[away] < R)
    assert 0.2 < out["near_inside"].mean() < 0.8


def test_gaussian_offsets_have_the_requested_std_and_uniform_points_fill_the_box():
    scan, camera = _sphere_scan(), _camera()
    settings = PointSettings(surface=10, near_per_sigma=4000, sigmas_m=(0.01, 0.05), uniform=4000,
                             bbox_padding_m=0.07)
    out = sample_points(scan, camera, settings, seed=2)
    q = _world(camera, out["near_xyz"])
    kind = out["near_kind"]
    # Isotropic offsets: their component along the (local) normal, |p| - r, has std sigma.
    for k, sigma in enumerate(settings.sigmas_m):
        signed = np.linalg.norm(q[kind == k], axis=1) - R
        assert abs(signed.std() / sigma - 1) < 0.1, (k, signed.std())
        assert abs(signed.mean()) < 0.1 * sigma + sigma**2 / R
    u = q[kind == len(settings.sigmas_m)]
    lo = scan.vertices.min(axis=0) - 0.07
    hi = scan.vertices.max(axis=0) + 0.07
    assert len(u) == 4000
    assert np.all(u >= lo - 1e-5) and np.all(u <= hi + 1e-5)
    extent = hi - lo
    assert np.all(u.min(axis=0) - lo < 0.01 * extent) and np.all(hi - u.max(axis=0) < 0.01 * extent)
    assert np.allclose(u.mean(axis=0), (lo + hi) / 2, atol=0.03 * extent.max())
    assert np.allclose(u.std(axis=0), extent / np.sqrt(12), rtol=0.05)


def _parity_along_z(points, vertices, faces):
    """Number of surface crossings of the ray p + t (0, 0, 1), t > 0, mod 2 (the classic test)."""
    tri = vertices[faces]
    a, b, c = tri[:, 0][None], tri[:, 1][None], tri[:, 2][None]
    p = points[:, None, :]
    # Barycentrics of the points' (x, y) in each triangle's (x, y) projection.
    det = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (c[..., 0] - a[..., 0]) * (b[..., 1] - a[..., 1])
    det = np.where(np.abs(det) < 1e-15, np.nan, det)
    l1 = ((p[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (c[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1])) / det
    l2 = ((b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (p[..., 0] - a[..., 0]) * (b[..., 1] - a[..., 1])) / det
    l0 = 1 - l1 - l2
    inside_tri = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    z = l0 * a[..., 2] + l1 * b[..., 2] + l2 * c[..., 2]
    hits = (inside_tri & (z > p[..., 2])).sum(axis=1)
    return hits % 2 == 1


def test_sphere_with_a_hole_keeps_labels_right_where_ray_parity_fails():
    scan = _sphere_scan(keep=lambda centroid: centroid[:, 2] <= 0.8 * R)
    camera = _camera()
    out = sample_points(scan, camera, PointSettings(near_per_sigma=4096, uniform=4096), seed=3)
    q = _world(camera, out["near_xyz"])
    dist = np.linalg.norm(q, axis=1)
    checked = (np.abs(dist - R) > MARGIN) & (q[:, 2] < 0.5 * R)
    inside = out["near_inside"].astype(bool)
    assert checked.sum() > 5000
    assert np.array_equal(inside[checked], dist[checked] < R)

    # Ray parity along +z: inside points below the hole see their ray leave through it.
    below_hole = checked & (dist < R) & (np.hypot(q[:, 0], q[:, 1]) < 0.4 * R)
    assert below_hole.sum() > 50
    parity = _parity_along_z(q[below_hole][:400], scan.vertices, scan.faces)
    assert (~parity).sum() > 0.9 * len(parity)   # ray parity calls nearly all of them outside
    assert inside[below_hole].all()              # the winding number does not


def test_overlapping_spheres_concatenated_overlap_is_inside():
    a = trimesh.creation.icosphere(subdivisions=4, radius=R)
    centres = np.array([[-0.3, 0.0, 0.0], [0.3, 0.0, 0.0]])
    vertices = np.concatenate([a.vertices + centres[0], a.vertices + centres[1]])
    faces = np.concatenate([a.faces, a.faces + len(a.vertices)])
    scan = Scan("two", Path("two.ply"), vertices, faces,
                vertex_colors=np.full((len(vertices), 3), 0.5, np.float32))
    camera = _camera(yaw=-50)
    out = sample_points(scan, camera, PointSettings(uniform=4096), seed=4)
    q = _world(camera, out["near_xyz"])
    d = np.linalg.norm(q[:, None, :] - centres[None], axis=2)  # (N, 2) distance to each centre
    away = (np.abs(d - R) > MARGIN).all(axis=1)
    truth = (d < R).any(axis=1)
    inside = out["near_inside"].astype(bool)
    assert np.array_equal(inside[away], truth[away])
    overlap = away & (d < R).all(axis=1)
    assert overlap.sum() > 200
    assert inside[overlap].all()


def test_vertex_colours_surface_and_near_albedo_by_hemisphere():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=R)
    red, blue = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    colours = np.where(mesh.vertices[:, 2:3] > 0, red, blue)
    scan = _sphere_scan(colours=colours)
    camera = _camera(yaw=70, pitch=-25)
    out = sample_points(scan, camera, PointSettings(), seed=5)

    z = _world(camera, out["surface_xyz"])[:, 2]
    albedo = out["surface_albedo"]
    assert (z > 0.2 * R).sum() > 500 and (z < -0.2 * R).sum() > 500
    assert np.allclose(albedo[z > 0.2 * R], red, atol=1e-6)
    assert np.allclose(albedo[z < -0.2 * R], blue, atol=1e-6)
    assert np.all((albedo >= 0) & (albedo <= 1))

    # Near points take the colour of their nearest surface point: on a sphere, the radial
    # projection, whose z / r is z / |p|.
    q = _world(camera, out["near_xyz"])
    dist = np.linalg.norm(q, axis=1)
    up, down = q[:, 2] / dist > 0.2, q[:, 2] / dist < -0.2
    just_outside_red = up & (dist > R + MARGIN) & (dist < R + 0.03)
    assert just_outside_red.sum() > 100
    assert np.allclose(out["near_albedo"][up], red, atol=1e-6)
    assert np.allclose(out["near_albedo"][down], blue, atol=1e-6)


TEXTURE = np.array([[[0.1, 0.2, 0.3], [0.9, 0.0, 0.5], [0.4, 0.4, 0.4], [1.0, 1.0, 0.0]],
                    [[0.0, 0.6, 1.0], [0.2, 0.8, 0.1], [0.7, 0.3, 0.9], [0.5, 0.5, 0.5]]], np.float32)  # H=2, W=4


def test_texture_lookup_by_hand():
    h, w = TEXTURE.shape[:2]
    centre = lambda i, j: ((j + 0.5) / w, 1 - (i + 0.5) / h)  # noqa: E731  texel (row i, col j)
    uv = np.array([centre(0, 0), centre(1, 2),
                   (1.0 / w, 1 - 0.5 / h),            # halfway between row 0's columns 0 and 1
                   (0.0, 1 - 0.5 / h),                # the left edge: column 0 and (wrapped) column 3
                   (0.5 / w, 0.5),                    # between rows 0 and 1 in column 0
                   (0.5 / w + 1.0, 1 - 0.5 / h - 2.0),  # texel (0, 0) again, one period away in u and v
                   (1.0 / w, 0.5)])                   # the middle of texels (0,0) (0,1) (1,0) (1,1)
    expect = np.array([TEXTURE[0, 0], TEXTURE[1, 2],
                       (TEXTURE[0, 0] + TEXTURE[0, 1]) / 2,
                       (TEXTURE[0, 0] + TEXTURE[0, 3]) / 2,
                       (TEXTURE[0, 0] + TEXTURE[1, 0]) / 2,
                       TEXTURE[0, 0],
                       TEXTURE[:, :2].reshape(-1, 3).mean(axis=0)])
    assert np.allclose(texture_lookup(TEXTURE, uv), expect, atol=1e-6)


def _quad_uv(xy):
    """The quad's UVs are affine in position: u = 0.9 x - 0.3, v = 1.2 y - 0.1 (both wrap)."""
    return np.column_stack([0.9 * xy[:, 0] - 0.3, 1.2 * xy[:, 1] - 0.1])


def _scipy_bilinear(uv):
    h, w = TEXTURE.shape[:2]
    coords = [(1 - uv[:, 1]) * h - 0.5, uv[:, 0] * w - 0.5]
    return np.stack([ndimage.map_coordinates(TEXTURE[..., c].astype(np.float64), coords, order=1,
                                             mode="grid-wrap") for c in range(3)], axis=1)


def test_textured_quad_albedo_matches_an_independent_bilinear_lookup():
    vertices = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    scan = Scan("quad", Path("quad.obj"), vertices, faces, uv=_quad_uv(vertices[:, :2]), texture=TEXTURE)
    camera = _camera(yaw=10, target=(1.0, 0.5, 0.0))
    out = sample_points(scan, camera, PointSettings(surface=500, near_per_sigma=300, uniform=300), seed=6)

    p = _world(camera, out["surface_xyz"])
    assert np.allclose(p[:, 2], 0, atol=1e-5)
    assert np.allclose(_world_normals(camera, out["surface_normal"]), [0, 0, 1], atol=1e-5)
    assert np.allclose(out["surface_albedo"], _scipy_bilinear(_quad_uv(p[:, :2])), atol=1e-5)

    # The nearest point of the quad is the point's (x, y) clamped to the quad.
    q = _world(camera, out["near_xyz"])
    nearest = np.column_stack([np.clip(q[:, 0], 0, 2), np.clip(q[:, 1], 0, 1)])
    assert np.allclose(out["near_albedo"], _scipy_bilinear(_quad_uv(nearest)), atol=1e-4)
    # An open sheet encloses nothing.
    assert not out["near_inside"].any()


def test_flat_box_normals_follow_the_renderers_crease_rule():
    box = trimesh.creation.box(extents=(0.4, 0.6, 0.2))
    box.unmerge_vertices()  # split corners: flat faces, as the renderer shades them
    scan = Scan("box", Path("box.ply"), np.asarray(box.vertices), np.asarray(box.faces),
                vertex_colors=np.full((len(box.vertices), 3), 0.3, np.float32))
    camera = _camera()
    out = sample_points(scan, camera, PointSettings(surface=2000), seed=7)
    p = _world(camera, out["surface_xyz"])
    n = _world_normals(camera, out["surface_normal"])
    half = np.array([0.2, 0.3, 0.1])
    on_face = np.abs(np.abs(p) - half) < 1e-6   # the axis whose face the point lies on
    assert np.all(on_face.sum(axis=1) >= 1)
    expected = np.where(on_face, np.sign(p), 0.0)
    single = on_face.sum(axis=1) == 1
    assert np.allclose(n[single], expected[single], atol=1e-5)
    assert np.allclose(out["surface_albedo"], 0.3, atol=1e-6)


def test_camera_frame_with_a_nontrivial_pose():
    centre = np.array([0.1, 0.9, -0.2])
    scan = _sphere_scan(centre=centre)
    camera = _camera(yaw=-130, pitch=35, distance=2.5, target=centre + [0.05, -0.1, 0.0], roll=20)
    out = sample_points(scan, camera, PointSettings(surface=1000), seed=8)
    gap = _tessellation_gap(scan, centre)
    p = camera.camera_to_world(out["surface_xyz"].astype(np.float64)) - centre
    r = np.linalg.norm(p, axis=1)
    assert r.max() <= R + 1e-5 and r.min() >= R - gap - 1e-5
    n = _world_normals(camera, out["surface_normal"])
    assert np.degrees(np.arccos(np.clip((n * p / r[:, None]).sum(1).min(), -1, 1))) < 2.0
    # In the camera frame the sphere is in front of the camera (+z forward), about 2.5 m away.
    assert np.all(out["surface_xyz"][:, 2] > 2.5 - 2 * R)
    assert not np.allclose(out["surface_xyz"], p + centre, atol=0.1)
    q = camera.camera_to_world(out["near_xyz"].astype(np.float64)) - centre
    dq = np.linalg.norm(q, axis=1)
    away = np.abs(dq - R) > MARGIN
    assert np.array_equal(out["near_inside"][away].astype(bool), dq[away] < R)


def test_deterministic_in_the_seed():
    scan, camera = _sphere_scan(), _camera()
    settings = PointSettings(surface=300, near_per_sigma=200, uniform=100)
    a = sample_points(scan, camera, settings, seed=11)
    b = sample_points(scan, camera, settings, seed=11)
    c = sample_points(scan, camera, settings, seed=12)
    for name in a:
        assert np.array_equal(a[name], b[name]), name
    for name in ("surface_xyz", "surface_normal", "near_xyz"):
        assert not np.array_equal(a[name], c[name]), name
    # Changing one batch's count does not reshuffle the others (one child stream per batch).
    d = sample_points(scan, camera, PointSettings(surface=50, near_per_sigma=200, uniform=100), seed=11)
    assert np.array_equal(a["near_xyz"], d["near_xyz"])
    assert np.array_equal(a["surface_xyz"][:50], d["surface_xyz"])
    e = sample_points(scan, camera, PointSettings(surface=300, near_per_sigma=50, uniform=100), seed=11)
    kind_a, kind_e = a["near_kind"], e["near_kind"]
    for k in range(3):
        assert np.array_equal(a["near_xyz"][kind_a == k][:50] if k < 2 else a["near_xyz"][kind_a == k],
                              e["near_xyz"][kind_e == k]), k


def test_zero_counts_and_precomputed_normals():
    from dataprep.inputs.normals import shading_normals

    scan, camera = _sphere_scan(), _camera()
    out = sample_points(scan, camera, PointSettings(surface=0, near_per_sigma=0, uniform=0), seed=0)
    assert out["surface_xyz"].shape == (0, 3) and out["near_xyz"].shape == (0, 3)
    assert out["near_inside"].shape == (0,) and out["near_kind"].dtype == np.uint8
    settings = PointSettings(surface=200, near_per_sigma=10, uniform=10)
    a = sample_points(scan, camera, settings, seed=1)
    b = sample_points(scan, camera, settings, seed=1, normals=shading_normals(scan.vertices, scan.faces))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    other = _sphere_scan(subdivisions=3)
    with pytest.raises(ValueError, match="another mesh"):
        sample_points(scan, camera, settings, seed=1, normals=shading_normals(other.vertices, other.faces))


@pytest.mark.parametrize("field, value", [("surface", -1), ("near_per_sigma", -5), ("uniform", -1),
                                          ("surface", 1.5), ("sigmas_m", (0.01, 0.0)),
                                          ("sigmas_m", (-0.1,)), ("sigmas_m", 0.01),
                                          ("bbox_padding_m", -0.01)])
def test_settings_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PointSettings(**{field: value}).validate()


def test_settings_accept_a_list_from_toml():
    settings = PointSettings(sigmas_m=[0.02, 0.1]).validate()
    assert settings.sigmas_m == (0.02, 0.1)


def test_scan_without_albedo_is_refused():
    scan = _sphere_scan()
    scan.vertex_colors = None
    with pytest.raises(ValueError, match="albedo"):
        sample_points(scan, _camera(), PointSettings(surface=10, near_per_sigma=1, uniform=1), seed=0)
