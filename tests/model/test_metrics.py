"""Evaluation metrics against values computed by hand."""
from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from model import metrics as M


# ---------------------------------------------------------------- surface sampling

def test_sample_surface_area_weighted_on_surface_and_seeded():
    box = trimesh.creation.box(extents=(2.0, 1.0, 1.0))
    points, normals = M.sample_surface(box, 20000, seed=3)
    assert points.shape == normals.shape == (20000, 3)
    half = np.array([1.0, 0.5, 0.5])
    on_face = np.isclose(np.abs(points), half, atol=1e-9)
    assert np.all(on_face.any(axis=1)) and np.all(np.abs(points) <= half + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    # normals are the outward face normals: +-x on the x faces
    x_face = on_face[:, 0]
    np.testing.assert_allclose(normals[x_face, 0], np.sign(points[x_face, 0]))
    # area weighting: the two 1x1 x-faces are 2 of the 10 m^2
    assert abs(x_face.mean() - 0.2) < 0.015
    again, _ = M.sample_surface(box, 20000, seed=3)
    np.testing.assert_array_equal(points, again)
    other, _ = M.sample_surface(box, 20000, seed=4)
    assert not np.array_equal(points, other)


# ---------------------------------------------------------------- Chamfer

def test_chamfer_by_hand():
    a = np.array([[0.0, 0.0, 0.0]])
    b = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    # a->b: min |a-b|^2 = 1; b->a: (1 + 4) / 2 = 2.5; 0.5 * (1 + 2.5)
    assert M.chamfer(a, b) == pytest.approx(1.75)
    assert M.chamfer(b, a) == pytest.approx(1.75)
    assert M.chamfer_e3(a, b) == pytest.approx(1750.0)


def test_chamfer_symmetric_and_zero_for_identical():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + 0.3
    assert M.chamfer(a, b) == pytest.approx(M.chamfer(b, a), rel=1e-12)
    assert M.chamfer(a, b) > 0
    assert M.chamfer(a, a) == 0.0
    assert M.chamfer(a, a[::-1]) == 0.0


def test_chamfer_is_squared_distance_in_scene_units():
    rng = np.random.default_rng(1)
    a = rng.random((50, 3)) * np.array([0.01, 0.01, 0.0])  # a flat patch in z = 0
    b = a + np.array([0.0, 0.0, 3.0])
    # nearest neighbour of each point is its own copy 3 m above/below: squared distance 9, not 3
    assert M.chamfer(a, b) == pytest.approx(9.0, rel=1e-9)


# ---------------------------------------------------------------- normal consistency

def test_normal_consistency():
    rng = np.random.default_rng(2)
    points = rng.normal(size=(400, 3))
    normals = M._unit(rng.normal(size=(400, 3)))
    assert M.normal_consistency(points, normals, points, normals) == pytest.approx(1.0)
    # absolute dot product: inward normals count as consistent
    assert M.normal_consistency(points, normals, points, -normals) == pytest.approx(1.0)
    z = np.tile([0.0, 0.0, 1.0], (400, 1))
    x = np.tile([1.0, 0.0, 0.0], (400, 1))
    assert M.normal_consistency(points, z, points, x) == pytest.approx(0.0, abs=1e-12)
    # 60 degrees everywhere -> cos 60 = 0.5
    tilted = np.tile([math.sin(math.pi / 3), 0.0, math.cos(math.pi / 3)], (400, 1))
    assert M.normal_consistency(points, z, points, tilted) == pytest.approx(0.5)


def test_normal_consistency_on_sampled_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    pa, na = M.sample_surface(sphere, 5000, seed=0)
    pb, nb = M.sample_surface(sphere, 5000, seed=1)
    assert M.normal_consistency(pa, na, pb, nb) > 0.99


# ---------------------------------------------------------------- volumetric IoU

def test_iou_of_offset_unit_cubes_is_one_third():
    a = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b.apply_translation((0.5, 0.0, 0.0))
    # intersection 0.5, union 1.5
    assert M.volumetric_iou(a, b, count=100000, seed=0) == pytest.approx(1.0 / 3.0, abs=0.01)
    assert M.volumetric_iou(a, a, count=20000, seed=0) == pytest.approx(1.0)


def test_iou_open_sphere_with_hole_vs_closed_sphere():
    closed = trimesh.creation.icosphere(subdivisions=3)
    # cut a hole: drop the faces around the north pole
    keep = closed.triangles_center[:, 2] < 0.9
    assert not keep.all()
    open_mesh = trimesh.Trimesh(closed.vertices, closed.faces[keep], process=False)
    assert not open_mesh.is_watertight
    assert M.volumetric_iou(open_mesh, closed, count=100000, seed=1) > 0.97
    # disjoint spheres
    far = closed.copy()
    far.apply_translation((3.0, 0.0, 0.0))
    assert M.volumetric_iou(closed, far, count=20000, seed=0) == 0.0


# ---------------------------------------------------------------- ICP / Kabsch

def _shape_points(count: int = 3000, seed: int = 0) -> np.ndarray:
    """An asymmetric sphere + box compound, sampled on its surface."""
    box = trimesh.creation.box(extents=(0.6, 0.3, 0.15))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.12)
    ball.apply_translation((0.25, 0.2, 0.05))
    stick = trimesh.creation.box(extents=(0.05, 0.05, 0.4))
    stick.apply_translation((-0.2, -0.1, 0.2))
    shape = trimesh.util.concatenate([box, ball, stick])
    points, _ = M.sample_surface(shape, count, seed=seed)
    return points


def test_icp_recovers_rotation_and_translation():
    source = _shape_points()
    axis = np.array([0.3, -0.5, 0.8])
    rotation = Rotation.from_rotvec(np.radians(20.0) * axis / np.linalg.norm(axis)).as_matrix()
    translation = np.array([0.03, -0.02, 0.05])
    target = M.apply_rigid(source, rotation, translation)
    r, t, rmse = M.rigid_icp(source, target, iterations=100)
    np.testing.assert_allclose(r, rotation, atol=1e-4)
    np.testing.assert_allclose(t, translation, atol=1e-4)
    assert rmse < 1e-4
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_icp_identity_and_no_scale():
    source = _shape_points(1000)
    r, t, rmse = M.rigid_icp(source, source)
    np.testing.assert_allclose(r, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t, 0.0, atol=1e-12)
    assert rmse == pytest.approx(0.0, abs=1e-12)
    # a scaled target cannot be matched exactly: the rotation stays orthonormal
    r, _, rmse = M.rigid_icp(source, 1.2 * source)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-10)
    assert rmse > 1e-3


def test_kabsch_exact_and_never_a_reflection():
    rng = np.random.default_rng(5)
    source = rng.normal(size=(100, 3))
    rotation = Rotation.random(random_state=7).as_matrix()
    r, t = M.kabsch(source, source @ rotation.T + 1.0)
    np.testing.assert_allclose(r, rotation, atol=1e-10)
    np.testing.assert_allclose(t, 1.0, atol=1e-10)
    # the best orthogonal map onto a mirror image is a reflection; Kabsch must refuse it
    mirrored = source * np.array([-1.0, 1.0, 1.0])
    r, _ = M.kabsch(source, mirrored)
    assert np.linalg.det(r) == pytest.approx(1.0)
    for seed in range(20):
        g = np.random.default_rng(seed)
        r, _ = M.kabsch(g.normal(size=(10, 3)), g.normal(size=(10, 3)))
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-10)


# ---------------------------------------------------------------- PSNR / SSIM

def test_psnr_known_mse():
    target = np.full((16, 16, 3), 0.4)
    pred = target + 0.1  # MSE = 0.01 -> 10 log10(1 / 0.01) = 20 dB
    assert M.psnr(pred, target) == pytest.approx(20.0)
    # data range 2: 10 log10(4 / 0.01) = 20 + 20 log10 2
    assert M.psnr(pred, target, data_range=2.0) == pytest.approx(20.0 + 20.0 * math.log10(2.0))
    assert M.psnr(target, target) == math.inf


def test_psnr_mask_counts_only_masked_pixels():
    target = np.zeros((8, 8, 3))
    pred = target.copy()
    pred[:4] = 0.1        # error 0.1 in the top half
    pred[4:] = 0.5        # large error in the bottom half, masked out
    mask = np.zeros((8, 8), bool)
    mask[:4] = True
    assert M.psnr(pred, target, mask=mask) == pytest.approx(20.0)
    with pytest.raises(ValueError):
        M.psnr(pred, target, mask=np.zeros((8, 8)))


def test_ssim_identical_noisy_and_data_range():
    rng = np.random.default_rng(0)
    image = np.clip(rng.random((48, 48, 3)) * 0.5 + np.linspace(0, 0.5, 48)[:, None, None], 0, 1)
    assert M.ssim(image, image) == pytest.approx(1.0)
    noisy = image + rng.normal(scale=0.05, size=image.shape)
    s1 = M.ssim(noisy, image, data_range=1.0)
    s2 = M.ssim(noisy, image, data_range=2.0)
    assert s1 < 1.0
    assert s2 > s1        # the same error is smaller relative to a larger range
    assert M.psnr(noisy, image, data_range=2.0) > M.psnr(noisy, image, data_range=1.0)


def test_ssim_matches_skimage_wang_settings_and_mask():
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(1)
    image = rng.random((32, 40, 3))
    noisy = image + rng.normal(scale=0.1, size=image.shape)
    expected = structural_similarity(noisy, image, data_range=1.0, channel_axis=-1, gaussian_weights=True,
                                     sigma=1.5, use_sample_covariance=False)
    assert M.ssim(noisy, image) == pytest.approx(expected)
    # masked: only the noise-free half is averaged, well away from the noisy half -> 1
    half = image.copy()
    half[:, 20:] = noisy[:, 20:]
    mask = np.zeros((32, 40), bool)
    mask[:, :6] = True
    assert M.ssim(half, image, mask=mask) == pytest.approx(1.0)
    assert M.ssim(half, image) < 1.0
    # greyscale works too
    assert M.ssim(image[..., 0], image[..., 0]) == pytest.approx(1.0)


# ---------------------------------------------------------------- angular error

def test_angular_error_of_rotated_normals():
    rng = np.random.default_rng(0)
    phi = rng.uniform(-math.pi, math.pi, size=(12, 12))
    normals = np.stack([np.sin(phi), np.zeros_like(phi), np.cos(phi)], axis=-1)  # in the xz plane
    rotated = normals @ Rotation.from_euler("y", 30.0, degrees=True).as_matrix().T  # about y
    mask = np.ones((12, 12), bool)
    mask[0] = False
    garbage = rotated.copy()
    garbage[0] = -normals[0]       # masked-out row would add 180-degree errors
    assert M.angular_error_deg(garbage, normals, mask) == pytest.approx(30.0)
    assert M.angular_error_deg(normals, normals, mask) == pytest.approx(0.0, abs=1e-5)
    assert M.angular_error_deg(-normals, normals, mask) == pytest.approx(180.0, abs=1e-5)
    # non-unit predictions are renormalised
    assert M.angular_error_deg(2.0 * rotated, normals, mask) == pytest.approx(30.0)


# ---------------------------------------------------------------- summary and LPIPS

def test_summarise_best_mean_std():
    values = [1.0, 2.0, 4.0, 5.0]
    # mean 3; deviations -2 -1 1 2 -> variance (4+1+1+4)/4 = 2.5
    up = M.summarise(values, higher_is_better=True)
    assert up == {"best": 5.0, "mean": 3.0, "std": pytest.approx(math.sqrt(2.5)), "n": 4}
    down = M.summarise(values, higher_is_better=False)
    assert down["best"] == 1.0 and down["mean"] == 3.0
    assert M.summarise([7.0], True) == {"best": 7.0, "mean": 7.0, "std": 0.0, "n": 1}
    with pytest.raises(ValueError):
        M.summarise([], True)


def test_lpips_never_fakes_a_number():
    image = np.zeros((64, 64, 3))
    value, reason = M.lpips_or_none(image, image)
    if importlib.util.find_spec("lpips") is None or importlib.util.find_spec("torchvision") is None:
        assert value is None
        assert isinstance(reason, str) and ("lpips" in reason or "torchvision" in reason)
    else:  # installed: either a real value or a stated reason (weights not cached), never both
        assert (value is None) != (reason is None)
        if value is not None:
            assert value == pytest.approx(0.0, abs=1e-6)
