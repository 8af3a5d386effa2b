"""model eval's wiring, against closed forms (issue 13, item 7): the mesh metrics of a predicted
sphere against a ground-truth sphere (which way ICP aligns, which points feed the IoU, what the
Chamfer measures), and SSIM where it has a closed form (constant images) or an independent
implementation (scipy's Gaussian filter), not skimage called with the same arguments."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from model import metrics
from model.evaluate import _mesh_metrics

R_TRUE, CENTRE = 0.3, np.array([0.05, -0.02, 2.5])    # the ground-truth person: a sphere in the camera frame


UNIFORM_KIND = 1    # near_kind of the uniform points: one Gaussian batch (kind 0) before them, as dataprep.render.points


def truth_points(count: int = 20_000, seed: int = 0) -> dict:
    """What a shard stores, drawn here in closed form: surface points and normals on the true sphere,
    and labelled points (inside = |p - c| < r): a batch of surface points offset by a 2 cm Gaussian
    (kind 0), then points uniform in a box around it (kind UNIFORM_KIND)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    gaussian = CENTRE + R_TRUE * directions + rng.normal(scale=0.02, size=(count, 3))
    uniform = CENTRE + rng.uniform(-0.45, 0.45, size=(4 * count, 3))
    near = np.concatenate([gaussian, uniform])
    return {"surface_xyz": CENTRE + R_TRUE * directions, "surface_normal": directions, "near_xyz": near,
            "near_inside": (np.linalg.norm(near - CENTRE, axis=1) < R_TRUE).astype(np.uint8),
            "near_kind": np.repeat(np.array([0, UNIFORM_KIND], np.uint8), [count, 4 * count])}


def predicted_sphere(radius: float, offset=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    mesh.apply_translation(CENTRE + np.asarray(offset))
    return mesh


def test_a_shifted_copy_of_the_truth_scores_as_the_truth_after_alignment():
    """ICP moves the prediction onto the truth and the IoU is taken on the moved mesh: a copy shifted
    by 6 cm scores IoU ~1 and Chamfer at its sampling floor. Controls: without alignment the same copy has IoU
    0.740 in closed form (two spheres of radius r at distance d: 1 - 3d/(4r) + d^3/(16 r^3) over
    1 + 3d/(4r) - d^3/(16 r^3)), which the wiring must beat."""
    points, shift = truth_points(), 0.06
    scores = _mesh_metrics(predicted_sphere(R_TRUE, (shift, 0, 0)), points, seed=0, uniform=UNIFORM_KIND)
    # Chamfer of two independent 20k-point samples of one sphere is ~0.02 (x 10^-3 m^2): the sampling floor.
    assert scores["iou"] > 0.98 and scores["chamfer_e3"] < 0.05 and scores["normal_consistency"] > 0.999, scores
    k = shift / R_TRUE
    overlap = 1 - 3 * k / 4 + k ** 3 / 16          # intersection / one sphere's volume
    unaligned_iou = overlap / (2 - overlap)
    assert unaligned_iou == pytest.approx(0.740, abs=0.001)
    uniform = points["near_kind"] == UNIFORM_KIND
    inside_shifted = np.linalg.norm(points["near_xyz"][uniform] - CENTRE - (shift, 0, 0), axis=1) < R_TRUE
    inside = points["near_inside"][uniform] > 0
    assert np.logical_and(inside, inside_shifted).sum() / np.logical_or(inside, inside_shifted).sum() == \
        pytest.approx(unaligned_iou, abs=0.02)      # the same estimator, unaligned: what a mis-wired IoU would give


def test_a_smaller_concentric_sphere_scores_its_closed_form_iou_and_chamfer():
    """A prediction of radius 0.25 inside a truth of 0.3: ICP leaves it concentric (symmetry), the
    IoU over points uniform in a box is the volume ratio (0.25 / 0.3)^3 = 0.579, and every
    nearest-neighbour distance is 5 cm, so Chamfer = 0.05^2 m^2 = 2.5 (x 10^-3). The near-point IoU
    uses every labelled point, most of them within 2 cm of the true surface where the 5 cm error
    lies: its value is counted here from the closed-form inside test of both spheres."""
    points = truth_points()
    scores = _mesh_metrics(predicted_sphere(0.25), points, seed=0, uniform=UNIFORM_KIND)
    assert scores["iou"] == pytest.approx((0.25 / R_TRUE) ** 3, abs=0.01)
    radius = np.linalg.norm(points["near_xyz"] - CENTRE, axis=1)
    near_iou = np.count_nonzero(radius < 0.25) / np.count_nonzero(radius < R_TRUE)     # the small one is inside
    assert scores["iou_near"] == pytest.approx(near_iou, abs=0.01) and scores["iou_near"] < scores["iou"] - 0.1
    # Without the uniform points' kind (no manifest) there is no uniform IoU, only the near one.
    unknown = _mesh_metrics(predicted_sphere(0.25), points, seed=0, uniform=None)
    assert unknown["iou"] is None and unknown["iou_near"] == scores["iou_near"]
    assert scores["chamfer_e3"] == pytest.approx(2.5, rel=0.05)
    assert scores["normal_consistency"] > 0.99


def test_no_mesh_gives_no_numbers():
    assert _mesh_metrics(None, truth_points(100), seed=0, uniform=UNIFORM_KIND) == {
        "chamfer_e3": None, "normal_consistency": None, "iou": None, "iou_near": None}


def test_ssim_of_constant_images_is_its_closed_form():
    """For constant images a and b the variances and covariance vanish and SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    with C1 = (0.01 L)^2 (Wang et al. 2004, eq. 13)."""
    for a, b, L in ((0.5, 0.25, 1.0), (0.9, 0.1, 1.0), (0.5, -0.5, 2.0)):
        c1 = (0.01 * L) ** 2
        expected = (2 * a * b + c1) / (a * a + b * b + c1)
        got = metrics.ssim(np.full((24, 24), a), np.full((24, 24), b), data_range=L)
        assert got == pytest.approx(expected, rel=1e-9), (a, b, L)


def hand_ssim(x: np.ndarray, y: np.ndarray, data_range: float = 1.0) -> float:
    """Wang et al. 2004 with an 11-tap Gaussian (sigma 1.5, truncated at 3.5 sigma) from scipy.ndimage,
    population statistics, mean over the map with the 5-pixel window border cropped."""
    blur = lambda image: ndimage.gaussian_filter(image, sigma=1.5, truncate=3.5, mode="reflect")  # noqa: E731
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    ssim_map = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return float(ssim_map[5:-5, 5:-5].mean())


def test_ssim_matches_a_hand_implementation():
    rng = np.random.default_rng(3)
    image = ndimage.gaussian_filter(rng.random((40, 48)), 2.0)
    noisy = image + rng.normal(scale=0.05, size=image.shape)
    assert metrics.ssim(noisy, image) == pytest.approx(hand_ssim(noisy, image), rel=1e-6)
    colour = np.stack([image, image[::-1], image[:, ::-1]], axis=-1)
    colour_noisy = colour + rng.normal(scale=0.05, size=colour.shape)
    per_channel = np.mean([hand_ssim(colour_noisy[..., k], colour[..., k]) for k in range(3)])
    assert metrics.ssim(colour_noisy, colour) == pytest.approx(per_channel, rel=1e-6)
    # Control: the constants C1, C2 of another data range (L = 2) give another number: the range is pinned.
    assert abs(math.log(metrics.ssim(noisy, image) / hand_ssim(noisy, image, data_range=2.0))) > 1e-3


def test_eval_takes_distinct_scans_first_then_their_next_views(tmp_path):
    """`model eval --max-examples 2` on a test set of two people, three views each, in two shards
    (the plan's order: all of a scan's views together) scores one view of each person, not two
    views of the first; the order is every scan's first view, then every scan's second, ..."""
    import json as json_module

    from dataprep.format.shards import write_shard
    from model.evaluate import distinct_scans_first

    def example(scan, view):
        return {"json": json_module.dumps({"scan": {"id": scan}}).encode(), "exr": b"", "npz": b""}

    write_shard(tmp_path / "shard-000000.tar", {f"ann_v{k:03d}": example("ann", k) for k in range(3)})
    write_shard(tmp_path / "shard-000001.tar", {f"bob_v{k:03d}": example("bob", k) for k in range(3)})
    order = [(path.name, key, scan) for path, key, scan in distinct_scans_first(tmp_path)]
    assert order == [("shard-000000.tar", "ann_v000", "ann"), ("shard-000001.tar", "bob_v000", "bob"),
                     ("shard-000000.tar", "ann_v001", "ann"), ("shard-000001.tar", "bob_v001", "bob"),
                     ("shard-000000.tar", "ann_v002", "ann"), ("shard-000001.tar", "bob_v002", "bob")]
    assert {scan for _, _, scan in order[:2]} == {"ann", "bob"}
