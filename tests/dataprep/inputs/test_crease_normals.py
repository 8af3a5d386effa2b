"""Shading normals per face corner, split at creases (issue 14, item 2), through the real pipeline
(build_scene + observe, clean_scan, the point sampler), against geometry computed here.

Oracles: a box's faces are planes, so every pixel's normal must be one of its six face axes, and
the one whose plane holds the point that pixel's depth unprojects to; a sphere's normal is the
direction from its centre to that point; a cylinder's cap is a plane and its side has no axial
component. The box is written three ways that must give the same maps: 8 corners shared by all
faces, 24 vertices (4 per face, own UVs), and the 24 run through clean_scan, which merges the
corners whose position and UV agree (8 of them here). The old per-vertex rule averaged the
merged corners' normals (and all of the 8-corner box's), so these fail with it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import coloured_scan
from dataprep.render.cameras import orbit_pose, orthographic, perspective
from dataprep.inputs.clean import clean_scan
from dataprep.render.observe import observe
from dataprep.render.points import PointSettings, sample_points
from dataprep.inputs.scan import Scan
from dataprep.render.scene import build_scene

# A box off the origin and turned by an arbitrary rotation, so that no face axis is a world axis.
CENTRE = np.array([0.05, -0.08, 0.03])
HALF = np.array([0.4, 0.3, 0.25])
_q = np.array([0.9, 0.2, -0.3, 0.25]) / np.linalg.norm([0.9, 0.2, -0.3, 0.25])
ROTATION = trimesh.transformations.quaternion_matrix(_q)[:3, :3]
AXES = np.concatenate([ROTATION.T, -ROTATION.T])  # (6, 3): the outward face normals, world frame
ON_AXIS = 1e-6    # |1 - |n . axis|| for a normal that is a face axis (float32 normals in Mitsuba)
ON_PLANE = 1e-4   # metres: an unprojected depth (float32 hit distance) on its face's plane

VIEWS = {  # corner-on views see three faces; the last looks from below with a roll
    "corner_perspective": perspective(64, 64, 32.0, orbit_pose(45.0, 35.0, 3.0)),
    "corner_orthographic": orthographic(64, 64, 1.5, orbit_pose(225.0, 30.0, 3.0)),
    "below_perspective": perspective(64, 48, 36.0, orbit_pose(-130.0, -25.0, 2.5, roll_deg=10.0)),
}


def _box_arrays(shared: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices, faces (CCW from outside) and UVs of the box: 8 shared corners, or 4 per face.

    A face's UVs are its corners' unit-cube coordinates on the face's own two axes, so corners
    of different faces at one position share a UV where those coordinates agree (8 of 24)."""
    bits = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], np.float64)
    corners = CENTRE + ((2 * bits - 1) * HALF) @ ROTATION.T
    vertices, uv, faces = [], [], []
    for axis in range(3):
        for side in (0, 1):
            ids = [i for i in range(8) if bits[i, axis] == side]
            others = [a for a in range(3) if a != axis]
            # Cyclic order around the face: (0,0), (1,0), (1,1), (0,1) in the face's two axes.
            ids.sort(key=lambda i: {(0, 0): 0, (1, 0): 1, (1, 1): 2, (0, 1): 3}[tuple(bits[i, others].astype(int))])
            quad = [len(vertices) + k for k in range(4)] if not shared else ids
            if not shared:
                vertices.extend(corners[ids])
                uv.extend(bits[ids][:, others])
            a, b, c, d = quad
            outward = (2 * side - 1) * ROTATION[:, axis]
            points = corners[ids]
            if np.dot(np.cross(points[1] - points[0], points[2] - points[0]), outward) < 0:
                a, b, c, d = d, c, b, a
            faces.extend([(a, b, c), (a, c, d)])
    if shared:
        return corners, np.array(faces, np.int64), None
    return np.array(vertices), np.array(faces, np.int64), np.array(uv)


def shared_box() -> Scan:
    vertices, faces, _ = _box_arrays(shared=True)
    return coloured_scan(trimesh.Trimesh(vertices, faces, process=False), 0.6, "box8")


def split_box() -> Scan:
    """24 vertices with own UVs and a constant 4x4 texture (clean_scan merges by position + UV)."""
    vertices, faces, uv = _box_arrays(shared=False)
    return Scan("box24", Path("box24.obj"), vertices, faces, uv=uv, texture=np.full((4, 4, 3), 0.6, np.float32))


def _cam_rotation(camera) -> np.ndarray:
    return camera.cam_to_world[:3, :3]


def box_normal_errors(maps: dict, camera) -> dict[str, np.ndarray]:
    """Per masked pixel and side: the normal's distance from the nearest face axis, whether it
    faces the right way, and the unprojected point's distance from that axis's face plane."""
    mask = maps["mask"].ravel() > 0
    _, directions = camera.pixel_rays()
    out = {}
    for side in ("front", "back"):
        n_world = maps[f"normal_{side}"].reshape(-1, 3)[mask] @ _cam_rotation(camera).T
        dots = n_world @ AXES.T                               # (N, 6)
        nearest = dots.argmax(axis=1)
        points = camera.unproject_depth(maps[f"depth_{side}"][..., 0])[mask]
        # Face k's plane: axis_k . (x - centre) = half extent along that axis.
        offsets = ((points - CENTRE) * AXES[nearest]).sum(axis=1) - np.tile(HALF, 2)[nearest]
        toward = (n_world * directions[mask]).sum(axis=1)
        out[side] = {"off_axis": 1.0 - dots.max(axis=1), "off_plane": np.abs(offsets),
                     "wrong_way": toward > 0 if side == "front" else toward < 0}
    return out


@pytest.fixture(scope="module")
def box_maps() -> dict:
    boxes = {"shared": shared_box(), "split": split_box()}
    boxes["cleaned"] = clean_scan(boxes["split"])
    return {(name, view): observe(build_scene(scan, camera), camera)
            for name, scan in boxes.items() for view, camera in VIEWS.items()}


def test_the_cleaned_box_really_has_merged_corners():
    cleaned = clean_scan(split_box())
    assert len(cleaned.vertices) == 16 and len(cleaned.faces) == 12   # 8 of the 24 corners merged
    assert len(shared_box().vertices) == 8


@pytest.mark.parametrize("box", ["shared", "split", "cleaned"])
@pytest.mark.parametrize("view", VIEWS)
def test_every_box_pixel_carries_the_axis_of_the_face_it_lies_on(box_maps, box, view):
    maps = box_maps[(box, view)]
    assert 0.15 < maps["mask"].mean() < 0.7
    for side, errors in box_normal_errors(maps, VIEWS[view]).items():
        assert errors["off_axis"].max() < ON_AXIS, (side, int((errors["off_axis"] >= ON_AXIS).sum()))
        assert errors["off_plane"].max() < ON_PLANE, (side, errors["off_plane"].max())
        assert not errors["wrong_way"].any(), side


@pytest.mark.parametrize("view", VIEWS)
def test_the_box_renders_the_same_however_its_corners_are_written(box_maps, view):
    reference = box_maps[("split", view)]
    for box in ("shared", "cleaned"):
        maps = box_maps[(box, view)]
        assert np.array_equal(maps["mask"], reference["mask"]), box
        for side in ("front", "back"):
            np.testing.assert_allclose(maps[f"normal_{side}"], reference[f"normal_{side}"], atol=1e-6, err_msg=box)
            np.testing.assert_allclose(maps[f"depth_{side}"], reference[f"depth_{side}"], atol=1e-5, err_msg=box)


@pytest.mark.parametrize("box", ["shared", "cleaned"])
def test_point_sampler_normals_on_the_box_are_its_face_axes(box):
    scan = shared_box() if box == "shared" else clean_scan(split_box())
    camera = VIEWS["corner_perspective"]
    out = sample_points(scan, camera, PointSettings(surface=3000, near_per_sigma=0, uniform=0), seed=3)
    n_world = out["surface_normal"].astype(np.float64) @ _cam_rotation(camera).T
    points = camera.camera_to_world(out["surface_xyz"].astype(np.float64))
    dots = n_world @ AXES.T
    nearest = dots.argmax(axis=1)
    assert (1.0 - dots.max(axis=1)).max() < ON_AXIS
    offsets = ((points - CENTRE) * AXES[nearest]).sum(axis=1) - np.tile(HALF, 2)[nearest]
    assert np.abs(offsets).max() < 1e-5            # float32 storage of points ~0.5 m from the camera's origin


# ------------------------------------------------------------------------------- smooth surfaces
def uv_sphere(radius: float, n_lon: int = 32, n_lat: int = 16) -> Scan:
    """A latitude-longitude sphere whose UV seam (u = 0 and u = 1 at azimuth 0, on +x) and poles
    are duplicated vertices at bit-identical positions with other UVs."""
    theta = np.linspace(0.0, np.pi, n_lat + 1)
    phi = 2 * np.pi * np.arange(n_lon + 1) / n_lon
    t, p = np.meshgrid(theta, phi, indexing="ij")
    grid = radius * np.stack([np.sin(t) * np.cos(p), np.cos(t), -np.sin(t) * np.sin(p)], axis=-1)
    grid[:, -1] = grid[:, 0]                              # the seam: same positions, u = 1
    grid[0], grid[-1] = (0.0, radius, 0.0), (0.0, -radius, 0.0)
    uv = np.stack(np.meshgrid(np.arange(n_lat + 1), np.arange(n_lon + 1), indexing="ij"), -1).reshape(-1, 2)
    uv = np.column_stack([uv[:, 1] / n_lon, 1.0 - uv[:, 0] / n_lat])
    vid = lambda i, j: i * (n_lon + 1) + j  # noqa: E731
    faces = []
    for i in range(n_lat):
        for j in range(n_lon):
            faces += [(vid(i, j), vid(i + 1, j), vid(i + 1, j + 1)), (vid(i, j), vid(i + 1, j + 1), vid(i, j + 1))]
    vertices, faces = grid.reshape(-1, 3), np.array(faces, np.int64)
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    has_area = np.linalg.norm(cross, axis=1) > 1e-12         # drops the pole rows' zero-area halves
    assert ((cross * tri.mean(axis=1)).sum(axis=1)[has_area] > 0).all()  # wound outward
    faces = faces[has_area]
    return Scan("uvsphere", Path("uvsphere.obj"), vertices, faces, uv=uv,
                texture=np.full((4, 4, 3), 0.5, np.float32))


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(axis=1), -1.0, 1.0)))


@pytest.mark.parametrize("clean", [False, True])
def test_a_uv_seam_does_not_show_on_a_smooth_sphere(clean):
    radius = 0.5
    scan = uv_sphere(radius)
    assert len(np.unique(scan.vertices, axis=0)) < len(scan.vertices)   # the seam and poles are duplicated
    if clean:
        scan = clean_scan(scan)
    # The seam (azimuth 0, on +x) faces the first camera's front maps and the second's back maps.
    for camera, side in ((perspective(96, 96, 30.0, orbit_pose(90.0, 12.0, 3.0)), "front"),
                         (perspective(96, 96, 30.0, orbit_pose(-90.0, -12.0, 3.0)), "back")):
        maps = observe(build_scene(scan, camera), camera)
        mask = maps["mask"].ravel() > 0
        _, directions = camera.pixel_rays()
        points = camera.unproject_depth(maps[f"depth_{side}"][..., 0])[mask]
        expected = points / np.linalg.norm(points, axis=1, keepdims=True)  # the sphere is at the origin
        got = maps[f"normal_{side}"].reshape(-1, 3)[mask] @ _cam_rotation(camera).T
        inner = np.abs((expected * directions[mask]).sum(axis=1)) > 0.3   # not grazing
        angle = _angles_deg(got, expected)[inner]
        near_seam = (np.abs(np.arctan2(-points[:, 2], points[:, 0])) < np.radians(8.0))[inner]
        assert near_seam.sum() > 200, side
        # Faceting alone: up to ~1.6 degrees (near the poles). A one-sided normal at the seam
        # tilts by up to half the 11.25-degree azimuth step.
        assert angle[near_seam].max() < 2.0, (side, angle[near_seam].max())
        assert angle.max() < 2.0, (side, angle.max())


def test_a_cylinder_keeps_flat_caps_and_smooth_sides():
    radius, height = 0.4, 0.8
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=32)  # rims shared by cap and side
    assert len(mesh.vertices) == 66
    camera = perspective(96, 96, 34.0, orbit_pose(20.0, 25.0, 3.0))
    # Tip the cylinder's z axis up (toward +y) so that the top cap and the side both show.
    turn = trimesh.transformations.rotation_matrix(np.radians(-60.0), [1, 0, 0])
    mesh.apply_transform(turn)
    axis = turn[:3, :3] @ [0, 0, 1.0]
    maps = observe(build_scene(coloured_scan(mesh, 0.5), camera), camera)
    mask = maps["mask"].ravel() > 0
    points = camera.unproject_depth(maps["depth_front"][..., 0])[mask]
    got = maps["normal_front"].reshape(-1, 3)[mask] @ _cam_rotation(camera).T
    along = points @ axis
    cap = np.abs(np.abs(along) - height / 2) < ON_PLANE
    side = np.abs(along) < height / 2 - 1e-3
    assert cap.sum() > 100 and side.sum() > 100 and (cap | side).mean() > 0.97
    # Caps: the cap's axis exactly, right up to the rim.
    assert (1.0 - np.abs(got[cap] @ axis)).max() < ON_AXIS
    # Sides: no axial part (the old rule mixed the cap into the rim), and close to the radial
    # direction: flat facets would be off by up to half the 11.25-degree section angle at their edges.
    assert np.abs(got[side] @ axis).max() < ON_AXIS
    radial = points[side] - np.outer(along[side], axis)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert _angles_deg(got[side], radial).max() < 3.0


# ---------------------------------------------------------------------------------- the rule itself
def test_corner_normals_do_not_depend_on_how_vertices_are_shared():
    from dataprep.inputs.normals import shading_normals

    corner = {}
    for name, scan in (("shared", shared_box()), ("split", split_box()), ("cleaned", clean_scan(split_box()))):
        result = shading_normals(scan.vertices, scan.faces)
        assert len(result.normals) == 24, name             # one vertex per (corner, face axis)
        assert np.array_equal(result.source[result.faces], scan.faces), name  # the split keeps positions
        corner[name] = result.normals[result.faces]        # (F, 3, 3): per face corner
        assert np.abs(np.abs(corner[name] @ AXES.T).max(axis=-1) - 1.0).max() < 1e-12, name
    assert np.array_equal(corner["shared"], corner["split"]) and np.array_equal(corner["split"], corner["cleaned"])


def test_a_smooth_mesh_is_not_split_and_its_normals_are_radial():
    from dataprep.inputs.normals import shading_normals

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    result = shading_normals(mesh.vertices, mesh.faces)
    assert len(result.normals) == len(mesh.vertices) and np.array_equal(result.faces, mesh.faces)
    radial = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    assert _angles_deg(result.normals, radial).max() < 1.0     # measured 0.68: the icosphere's own irregularity


def test_shallow_creases_stay_smooth_and_two_sided_sheets_keep_both_sides():
    from dataprep.inputs.normals import shading_normals

    # A roof of two quads meeting at 40 degrees along x = 0 (under the 60-degree crease angle).
    # Mirror-symmetric triangulation, so the ridge's area-weighted normal is exactly +y.
    h = np.tan(np.radians(20.0))
    vertices = np.array([[-1, -h, 0], [0, 0, 0], [1, -h, 0], [-1, -h, 1], [0, 0, 1], [1, -h, 1]], np.float64)
    faces = np.array([[0, 4, 1], [0, 3, 4], [1, 4, 2], [4, 5, 2]])
    result = shading_normals(vertices, faces)
    assert len(result.normals) == 6
    np.testing.assert_allclose(result.normals[[1, 4]], [[0, 1, 0], [0, 1, 0]], atol=1e-12)
    # The same roof also wound the other way (the back of a sheet, kept by cleaning): the two sides'
    # corners at one vertex face opposite ways instead of cancelling.
    result = shading_normals(vertices, np.concatenate([faces, faces[:, ::-1]]))
    front, back = result.normals[result.faces[:4]], result.normals[result.faces[4:, ::-1]]
    assert (front[..., 1] > 0.9).all()
    np.testing.assert_allclose(back, -front, atol=1e-12)


def test_zero_area_faces_add_no_vertices_and_no_nans():
    from dataprep.inputs.normals import shading_normals

    vertices, faces, _ = _box_arrays(shared=True)
    faces = np.concatenate([faces, [[0, 0, 1], [2, 3, 3]]])  # repeated corners: zero area
    result = shading_normals(vertices, faces)
    assert len(result.normals) == 24 and np.isfinite(result.normals).all()


def test_the_smooth_position_shortcut_changes_no_bit(assets, monkeypatch):
    """Positions whose faces all lie near their mean skip the pairwise crease test; forcing the
    pairwise test everywhere must give the same bits (CesiumMan has real creases; with its faces
    also wound the other way every position is creased)."""
    import dataprep.inputs.normals as normals
    from dataprep.inputs.scans import load_scan_path

    scan = load_scan_path(assets / "scans" / "CesiumMan" / "CesiumMan.glb")
    for faces in (scan.faces, np.concatenate([scan.faces, scan.faces[:, ::-1]])):
        fast = normals.shading_normals(scan.vertices, faces)
        monkeypatch.setattr(normals, "SMOOTH_CONE_DEG", 0.0)  # no face is within 0 degrees of a mean
        slow = normals.shading_normals(scan.vertices, faces)
        monkeypatch.undo()
        assert len(fast.normals) > len(scan.vertices)
        for a, b in ((fast.source, slow.source), (fast.faces, slow.faces), (fast.normals, slow.normals)):
            assert np.array_equal(a, b)
