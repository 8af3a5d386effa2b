"""model.meshing: marching cubes of an SDF, coarse-to-fine, oriented, coloured, exported.

Measured timings (sphere SDF, CPU) are in the module report; 512^3 is not run here.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from dataprep.format.colour import linear_to_srgb
from model.config import tiny
from model.fields import ConditionedField, SDFField
from model.meshing import (MeshResult, export_mesh, extract_field_mesh, extract_mesh, field_albedo, field_sdf,
                           person_bounds)
from model.normalise import SCENE_HALF_EXTENT_M

CENTRE = torch.tensor([0.05, -0.02, 2.5])
RADIUS = 0.3
Z_REF = 2.5
BOUNDS = person_bounds(Z_REF)


def sphere_sdf(p: torch.Tensor) -> torch.Tensor:
    return (p - CENTRE.to(p)).norm(dim=-1) - RADIUS


def gradient_colour(p: torch.Tensor) -> torch.Tensor:
    """Linear albedo varying over the sphere: x and z mapped to [0, 1], a constant green."""
    q = (p - CENTRE.to(p)) / (2 * RADIUS) + 0.5
    return torch.stack([q[:, 0], torch.full_like(q[:, 0], 0.2), q[:, 2]], dim=-1).clamp(0, 1)


@pytest.fixture(scope="module")
def sphere128() -> MeshResult:
    return extract_mesh(sphere_sdf, *BOUNDS, resolution=128)


@pytest.fixture(scope="module")
def sphere128_dense() -> MeshResult:
    return extract_mesh(sphere_sdf, *BOUNDS, resolution=128, coarse=None)


def test_person_bounds_centre_on_the_scan():
    lo, hi = person_bounds(2.5)
    np.testing.assert_allclose(lo, [-1.0, -1.0, 1.5])
    np.testing.assert_allclose(hi, [1.0, 1.0, 3.5])
    lo, hi = person_bounds(torch.tensor([3.0]), half=0.5)
    np.testing.assert_allclose(lo, [-0.5, -0.5, 2.5])
    np.testing.assert_allclose(hi, [0.5, 0.5, 3.5])


def test_sphere_geometry(sphere128):
    mesh = sphere128.mesh
    assert mesh is not None and sphere128.reason is None
    c = CENTRE.numpy().astype(np.float64)
    distance = np.linalg.norm(mesh.vertices - c, axis=1)
    assert abs(distance.mean() / RADIUS - 1) < 0.01
    assert abs(mesh.area / (4 * math.pi * RADIUS ** 2) - 1) < 0.02
    assert mesh.volume > 0
    assert abs(mesh.volume / (4 / 3 * math.pi * RADIUS ** 3) - 1) < 0.03
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert not sphere128.open_at_boundary
    # Vertices are in the SDF's frame (metres), on the surface up to marching cubes' linear interpolation.
    assert np.abs(distance - RADIUS).max() < 0.2 * np.linalg.norm(sphere128.spacing)


def test_normals_point_outward(sphere128):
    mesh = sphere128.mesh
    outward = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - CENTRE.numpy())
    assert (outward > 0).all()


def test_coarse_to_fine_matches_dense_with_far_fewer_evaluations(sphere128, sphere128_dense):
    fine, dense = sphere128, sphere128_dense
    assert dense.evaluations == dense.dense_evaluations == 128 ** 3
    assert fine.dense_evaluations == 128 ** 3
    assert fine.evaluations < 0.3 * dense.evaluations
    assert fine.mesh.vertices.shape == dense.mesh.vertices.shape
    np.testing.assert_array_equal(fine.mesh.faces, dense.mesh.faces)
    assert np.abs(fine.mesh.vertices - dense.mesh.vertices).max() == 0.0


def scaled_wavy(p: torch.Tensor) -> torch.Tensor:
    """Not a distance: |grad| ~ 0.1, a ripple and three components, so the band test alone misses blocks."""
    d1 = sphere_sdf(p)
    d2 = (p - torch.tensor([-0.5, 0.3, 2.2])).norm(dim=-1) - 0.15
    return 0.1 * torch.minimum(d1, d2) + 0.01 * torch.sin(20 * p[:, 0])


def test_refinement_recovers_blocks_the_band_misses():
    dense = extract_mesh(scaled_wavy, *BOUNDS, resolution=80, coarse=None)
    assert dense.mesh.body_count == 3
    # band 0: only coarse sign changes seed the refinement; the flood through the block faces finds the rest.
    fine = extract_mesh(scaled_wavy, *BOUNDS, resolution=80, coarse=16, band=0.0)
    assert fine.refine_passes >= 1 and fine.evaluations < 0.3 * dense.evaluations
    assert fine.mesh.vertices.shape == dense.mesh.vertices.shape
    np.testing.assert_array_equal(fine.mesh.faces, dense.mesh.faces)
    assert np.abs(fine.mesh.vertices - dense.mesh.vertices).max() == 0.0
    assert fine.mesh.is_watertight
    # The documented limit: a component that holds no coarse sample and never comes within the band of one
    # is not seen (blocks of 0.2 m here, band 0).
    coarser = extract_mesh(scaled_wavy, *BOUNDS, resolution=80, coarse=12, band=0.0)
    assert coarser.mesh.body_count == 2


def test_no_zero_crossing_returns_a_reason():
    for fill, sign in ((1.0, "max d = 1"), (-2.0, "min d = -2")):
        for coarse in (32, None):
            result = extract_mesh(lambda p: torch.full(p.shape[:1], fill), *BOUNDS, resolution=40, coarse=coarse)
            assert result.mesh is None
            assert result.reason.startswith("SDF has no zero crossing in the box") and sign in result.reason


def test_non_finite_sdf_returns_a_reason():
    result = extract_mesh(lambda p: sphere_sdf(p) / (p[:, 0] > 0).float() * 0, *BOUNDS, resolution=24)
    assert result.mesh is None and "non-finite" in result.reason


def test_surface_cut_by_the_box_is_reported_open():
    result = extract_mesh(sphere_sdf, [0.05, -0.5, 2.0], [0.6, 0.5, 3.0], resolution=48)
    assert result.open_at_boundary and not result.mesh.is_watertight


def test_vertex_colours_are_applied():
    result = extract_mesh(sphere_sdf, *BOUNDS, resolution=48, vertex_colors_fn=gradient_colour)
    mesh = result.mesh
    linear = mesh.vertex_attributes["albedo_linear"]
    expected = gradient_colour(torch.as_tensor(mesh.vertices, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(linear, expected, atol=1e-6)
    assert mesh.visual.kind == "vertex"
    rgba = mesh.visual.vertex_colors
    assert rgba.dtype == np.uint8 and (rgba[:, 3] == 255).all()
    np.testing.assert_array_equal(rgba[:, :3], np.round(linear_to_srgb(linear) * 255).astype(np.uint8))
    assert rgba[:, 0].min() < 40 and rgba[:, 0].max() > 220       # the gradient spans the range


@pytest.mark.parametrize("suffix", [".ply", ".glb", ".obj"])
def test_export_and_reload(tmp_path, suffix):
    mesh = extract_mesh(sphere_sdf, *BOUNDS, resolution=48, vertex_colors_fn=gradient_colour).mesh
    path = export_mesh(mesh, tmp_path / f"sphere{suffix}")
    back = trimesh.load(path, force="mesh", process=False)
    assert len(back.vertices) == len(mesh.vertices) and len(back.faces) == len(mesh.faces)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    if suffix == ".obj":   # sRGB 8-bit as floats after each "v x y z", read from the text itself
        rows = [line.split()[1:] for line in path.read_text().splitlines() if line.startswith("v ")]
        rgb = np.array([[float(v) for v in row[3:6]] for row in rows])
        np.testing.assert_array_equal(np.round(rgb * 255).astype(np.uint8), mesh.visual.vertex_colors[:, :3])
        assert rgb[:, 0].min() < 40 / 255 and rgb[:, 0].max() > 220 / 255    # the gradient, not a constant
        return
    assert back.visual.kind == "vertex"
    colours = np.asarray(back.visual.vertex_colors)
    if suffix == ".glb":   # glTF COLOR_0 is linear
        expected = np.round(mesh.vertex_attributes["albedo_linear"] * 255).astype(np.uint8)
    else:                  # PLY: sRGB 8-bit, as stored on the mesh
        expected = mesh.visual.vertex_colors[:, :3]
    np.testing.assert_array_equal(colours[:, :3], expected)


def test_export_rejects_unknown_format(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(ValueError, match="unsupported"):
        export_mesh(mesh, tmp_path / "x.stl")


# --- the model's field ------------------------------------------------------------------------------------------

def learned_field(z_refs=(2.5, 2.9)) -> ConditionedField:
    cfg = tiny().network
    torch.manual_seed(0)
    f = SDFField(cfg)
    with torch.no_grad():                       # leave the init so the image features matter
        for p in f.parameters():
            p.add_(0.02 * torch.randn_like(p))
    r = cfg.resolution
    fx = (r / 2) / math.tan(math.radians(30.0) / 2)
    K = torch.tensor([[fx, 0.0, (r - 1) / 2], [0.0, fx, (r - 1) / 2], [0.0, 0.0, 1.0]]).expand(len(z_refs), 3, 3)
    features = torch.randn(len(z_refs), cfg.feature_dim, r, r)
    return ConditionedField(f, features, K.clone(), torch.tensor(z_refs))


def test_field_adapters_evaluate_one_example():
    field = learned_field()
    points = torch.tensor([0.0, 0.0, 2.7]) + 0.3 * torch.randn(2, 50, 3)
    with torch.no_grad():
        d, albedo = field(points)
        for i in range(2):
            torch.testing.assert_close(field_sdf(field, i)(points[i]), d[i] * SCENE_HALF_EXTENT_M)
            torch.testing.assert_close(field_albedo(field, i)(points[i]), albedo[i])
    assert not torch.allclose(d[0], d[1])
    with pytest.raises(IndexError):
        field_sdf(field, 2)


def test_mesh_of_the_initial_field():
    """f starts as a sphere of init_radius around the scan centre: the mesh is that sphere, with albedo."""
    cfg = tiny().network
    torch.manual_seed(0)
    f = SDFField(cfg)
    r = cfg.resolution
    field = ConditionedField(f, torch.zeros(2, cfg.feature_dim, r, r), torch.eye(3).expand(2, 3, 3),
                             torch.tensor([2.5, 3.1]))
    result = extract_field_mesh(field, 1, resolution=64)
    mesh = result.mesh
    assert mesh.is_watertight and mesh.volume > 0
    radius = np.linalg.norm(mesh.vertices - [0.0, 0.0, 3.1], axis=1)
    assert abs(radius.mean() - cfg.init_radius * SCENE_HALF_EXTENT_M) < 0.02
    albedo = mesh.vertex_attributes["albedo_linear"]
    assert albedo.shape == (len(mesh.vertices), 3) and ((albedo > 0.4) & (albedo < 0.6)).all()
    assert result.evaluations < 0.5 * result.dense_evaluations


def test_learned_field_coarse_to_fine_matches_dense():
    field = learned_field()
    lo, hi = person_bounds(2.9)
    kwargs = dict(resolution=48, vertex_colors_fn=field_albedo(field, 1))
    dense = extract_mesh(field_sdf(field, 1), lo, hi, coarse=None, **kwargs)
    fine = extract_mesh(field_sdf(field, 1), lo, hi, coarse=12, chunk=4096, **kwargs)
    assert dense.mesh is not None and fine.evaluations < dense.evaluations
    np.testing.assert_array_equal(fine.mesh.faces, dense.mesh.faces)
    np.testing.assert_allclose(fine.mesh.vertices, dense.mesh.vertices, atol=1e-6)
    np.testing.assert_allclose(fine.mesh.vertex_attributes["albedo_linear"],
                               dense.mesh.vertex_attributes["albedo_linear"], atol=1e-6)
