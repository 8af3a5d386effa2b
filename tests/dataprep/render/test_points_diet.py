"""The points stage's cheaper settings (issue 17, item 4; benchmarks/points_diet.py), checked
against exact answers: the closed-form inside of a sphere and a box, libigl's exact (every face,
double precision) winding number near a hole, bit-identity where a change claims it, and
byte-identical npz for the same seed."""
from __future__ import annotations

import io
import zipfile
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh

from dataprep.render import points
from dataprep.synth.adversarial import grid_box
from dataprep.render.cameras import orbit_pose, perspective
from dataprep.render.points import (WINDING_ACCURACY, WINDING_RECHECK_ACCURACY, WINDING_RECHECK_BAND, PointSampler,
                             PointSettings, texture_lookup)
from dataprep.inputs.scan import Scan
from dataprep.format.shards import NPZ_STORED, decode_npz, encode_npz

R = 0.5
SURFACE_BAND_M = 1e-4   # labels may go either way this close to the surface
NEAR = PointSettings(surface=0, near_per_sigma=3000, sigmas_m=(0.002, 0.01), uniform=1000)


def _scan(vertices, faces, name="mesh", **albedo) -> Scan:
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if not albedo:
        albedo = {"vertex_colors": np.full((len(vertices), 3), 0.5, np.float32)}
    return Scan(name, Path(f"{name}.ply"), vertices, faces, **albedo)


def _camera():
    return perspective(64, 64, 30.0, orbit_pose(30.0, 10.0, 3.0))


def _sphere():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=R)
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    gap = R - np.abs((n / np.linalg.norm(n, axis=1, keepdims=True) * tri[:, 0]).sum(axis=1)).min()

    def truth(q):  # inside, and how far from the analytic surface a label is trusted
        d = np.linalg.norm(q, axis=1)
        return d < R, np.abs(d - R) > gap + SURFACE_BAND_M
    return mesh, truth


def _box():
    mesh = grid_box(side=1.0, depth=0.5, levels=5)       # flat faces: the mesh is the closed form
    half = np.array([0.5, 0.5, 0.25])

    def truth(q):
        outside = np.abs(q) - half
        inside = (outside < 0).all(axis=1)
        distance = np.where(inside, -outside.max(axis=1), np.linalg.norm(np.maximum(outside, 0), axis=1))
        return inside, distance > SURFACE_BAND_M
    return mesh, truth


@pytest.mark.parametrize("shape", [_sphere, _box], ids=["sphere", "box"])
def test_labels_match_the_closed_form_and_the_exact_winding_number(shape):
    mesh, truth = shape()
    scan = _scan(mesh.vertices, mesh.faces)
    sampler = PointSampler(scan)
    q = sampler.draw(NEAR, seed=7)["near_xyz"]
    w = sampler.winding_numbers(q)
    inside, trusted = truth(q)
    assert trusted.mean() > 0.9 and 0.2 < inside.mean() < 0.8
    assert np.array_equal(w[trusted] > 0.5, inside[trusted])

    exact = igl.winding_number(scan.vertices, scan.faces, q)
    off_surface = np.sqrt(sampler.nearest_surface(q)[0]) > SURFACE_BAND_M
    assert np.array_equal((w > 0.5)[off_surface], (exact > 0.5)[off_surface])
    # The re-check's premise: the coarse pass errs by far less than the band it re-checks. This
    # fails if WINDING_ACCURACY is lowered to 1.0 (errors ~0.2 here, ~0.4 on the synthetic person).
    coarse = sampler.winding.winding_number(q, WINDING_ACCURACY)
    assert np.abs(coarse - exact)[off_surface].max() < WINDING_RECHECK_BAND / 2

    # sample() labels its near points with exactly these winding numbers.
    out = sampler.sample(_camera(), NEAR, seed=7)
    assert np.array_equal(out["near_inside"], (w > 0.5).astype(np.uint8))


def _holed_sphere(n=20000):
    """A sphere with its cap removed (one hole), and n points around the hole's rim."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=R)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces, np.int64)
    faces = faces[vertices[faces].mean(axis=1)[:, 2] <= 0.6 * R]
    rng = np.random.default_rng(0)
    rim = igl.boundary_loop(faces)
    return _scan(vertices, faces, "holed"), vertices[rng.choice(rim, n)] + rng.normal(0.0, 0.02, (n, 3))


def test_labels_near_a_hole_agree_with_the_exact_winding_number(monkeypatch):
    """Points around the rim of a hole, where the exact w passes through 0.5: the coarse pass alone
    flips labels there; with the re-check none flips where the exact w is farther than 1e-3 from
    0.5 (the re-check's accuracy errs by ~6e-5 on this mesh)."""
    scan, q = _holed_sphere()
    sampler = PointSampler(scan)
    exact = igl.winding_number(scan.vertices, scan.faces, q)
    decided = (np.abs(exact - 0.5) > 1e-3) & (np.sqrt(sampler.nearest_surface(q)[0]) > SURFACE_BAND_M)
    assert decided.sum() > 15000 and (np.abs(exact - 0.5) < 0.05).sum() > 1000   # many points near the threshold

    flips = lambda w: int((((w > 0.5) != (exact > 0.5)) & decided).sum())  # noqa: E731
    assert flips(sampler.winding_numbers(q)) == 0
    monkeypatch.setattr(points, "WINDING_RECHECK_BAND", 0.0)               # the coarse pass alone
    assert flips(sampler.winding_numbers(q)) >= 5


def _texture_lookup_2d(texture, uv):
    """The lookup as it was (2-D fancy index), to check the flat gather bit for bit."""
    h, w = texture.shape[:2]
    x, y = uv[:, 0] * w - 0.5, (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    c0, c1, r0, r1 = np.mod(x0, w), np.mod(x0 + 1, w), np.mod(y0, h), np.mod(y0 + 1, h)
    t = lambda r, c: texture[r, c].astype(np.float64)  # noqa: E731
    return (t(r0, c0) * (1 - fx) + t(r0, c1) * fx) * (1 - fy) + (t(r1, c0) * (1 - fx) + t(r1, c1) * fx) * fy


def test_shuffled_queries_and_the_flat_texture_gather_are_bit_identical():
    scan, rim = _holed_sphere(2000)
    sampler = PointSampler(scan)
    q = np.concatenate([sampler.draw(NEAR, seed=3)["near_xyz"], rim])
    direct = sampler.nearest.squared_distance(sampler.surface.vertices, sampler.surface.faces, q)
    for got, want in zip(sampler.nearest_surface(q), direct):
        assert np.array_equal(got, np.asarray(want).reshape(got.shape))
    w = sampler.winding_numbers(q)
    coarse = sampler.winding.winding_number(q, WINDING_ACCURACY)
    unsure = np.abs(coarse - 0.5) < WINDING_RECHECK_BAND
    assert 100 < unsure.sum() < len(q) / 2       # the rim's points are re-checked, most others not
    assert np.array_equal(w[~unsure], coarse[~unsure])
    assert np.array_equal(w[unsure], sampler.winding.winding_number(q[unsure], WINDING_RECHECK_ACCURACY))

    rng = np.random.default_rng(1)
    texture = rng.random((37, 53, 3)).astype(np.float32)
    uv = rng.uniform(-1.5, 2.5, (5000, 2))
    assert np.array_equal(texture_lookup(texture, uv), _texture_lookup_2d(texture, uv))
    strided = rng.random((37, 106, 3)).astype(np.float32)[:, ::2]          # not contiguous
    assert np.array_equal(texture_lookup(strided, uv), _texture_lookup_2d(strided, uv))


def test_npz_bytes_are_deterministic_and_only_the_named_members_are_stored():
    rng = np.random.default_rng(2)
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=R)
    scan = _scan(mesh.vertices, mesh.faces, "textured", uv=rng.random((len(mesh.vertices), 2)),
                 texture=rng.random((16, 24, 3)).astype(np.float32))
    settings = PointSettings(surface=500, near_per_sigma=300, uniform=100)
    camera = _camera()
    sampler = PointSampler(scan)
    first = encode_npz(sampler.sample(camera, settings, seed=5))
    sampler.sample(camera, PointSettings(surface=10, near_per_sigma=7, uniform=3), seed=5)  # another query count
    assert encode_npz(sampler.sample(camera, settings, seed=5)) == first
    assert encode_npz(PointSampler(scan).sample(camera, settings, seed=5)) == first
    assert encode_npz(sampler.sample(camera, settings, seed=6)) != first

    with zipfile.ZipFile(io.BytesIO(first)) as archive:
        kinds = {info.filename.removesuffix(".npy"): info.compress_type for info in archive.infolist()}
    assert set(NPZ_STORED) < set(kinds)
    assert kinds == {name: zipfile.ZIP_STORED if name in NPZ_STORED else zipfile.ZIP_DEFLATED for name in kinds}
    decoded = decode_npz(first)
    arrays = sampler.sample(camera, settings, seed=5)
    assert list(decoded) == sorted(arrays) and all(np.array_equal(decoded[k], arrays[k]) for k in arrays)
