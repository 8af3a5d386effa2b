"""Evaluation metrics of the paper (Sec. 4, "Test dataset and metrics"), one small pure function each.

3D metrics (computed after rigid ICP alignment of the prediction to the ground truth):
    Ch.  bi-directional Chamfer distance, reported x10^-3     -> chamfer, chamfer_e3
    NC   normal consistency                                   -> normal_consistency
    IoU  volumetric intersection over union                   -> volumetric_iou
    ICP  rigid point-to-point alignment                       -> rigid_icp, kabsch, apply_rigid
Image (pixel-aligned) metrics on renders:
    PSNR, SSIM for albedo and shaded colour                   -> psnr, ssim
    Ang. mean angular error in degrees for normal renders     -> angular_error_deg
    LPIPS (only if the package and weights are present)       -> lpips_or_none
Aggregation over the N samples drawn per test image:
    best-of-N, mean and std                                   -> summarise

Conventions (docs/format.md): normals are unit camera-frame vectors, albedo is linear [0, 1],
lengths are metres. Images are channels-last (H, W, C) arrays; masks are (H, W), nonzero = use.
Every function is deterministic given its seed; none downloads anything.
"""
from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

__all__ = ["sample_surface", "chamfer", "chamfer_e3", "normal_consistency", "volumetric_iou", "kabsch",
           "rigid_icp", "apply_rigid", "psnr", "ssim", "angular_error_deg", "lpips_or_none", "summarise"]


# ----------------------------------------------------------------------------------------------
# 3D metrics
# ----------------------------------------------------------------------------------------------

def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`count` points uniformly distributed over the mesh surface (area-weighted) and their normals.

    A face is drawn with probability area / total area, then a point uniformly inside it with
    barycentrics (1 - sqrt(u), sqrt(u) (1 - v), sqrt(u) v), u, v ~ U[0, 1), all from
    numpy.random.default_rng(seed). Normals are the unit geometric face normals (mesh.face_normals,
    i.e. following the face winding). Returns (count, 3) float64 points and normals.
    """
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    areas = np.asarray(mesh.area_faces, np.float64)
    total = areas.sum()
    if len(faces) == 0 or not total > 0:
        raise ValueError("mesh has no surface area to sample")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(faces), size=count, p=areas / total)
    u, v = rng.random(count), rng.random(count)
    su = np.sqrt(u)
    corners = vertices[faces[face]]                                    # (count, 3, 3)
    points = ((1.0 - su)[:, None] * corners[:, 0] + (su * (1.0 - v))[:, None] * corners[:, 1]
              + (su * v)[:, None] * corners[:, 2])
    normals = np.asarray(mesh.face_normals, np.float64)[face]
    return points, normals


def _points(points) -> np.ndarray:
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"expected a non-empty (N, 3) point array, got shape {points.shape}")
    return points


def chamfer(points_a, points_b) -> float:
    """Bi-directional Chamfer distance, in m^2 (squared scene units).

    Pinned definition: the symmetric mean of SQUARED nearest-neighbour Euclidean distances,

        Ch(A, B) = 0.5 * ( mean_{a in A} min_{b in B} |a - b|^2 + mean_{b in B} min_{a in A} |a - b|^2 ).

    Nearest neighbours by scipy.spatial.cKDTree (exact). Symmetric in A and B, 0 iff the sets are
    equal. Not a square root, not a sum of the two directions. The paper's tables print this
    value in units of 10^-3 (its "Chamfer x 10^-3"): see chamfer_e3.
    """
    a, b = _points(points_a), _points(points_b)
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    return float(0.5 * (np.mean(d_ab ** 2) + np.mean(d_ba ** 2)))


def chamfer_e3(points_a, points_b) -> float:
    """chamfer(points_a, points_b) expressed in units of 10^-3 m^2 (value / 1e-3), as the tables report it."""
    return chamfer(points_a, points_b) / 1e-3


def _unit(vectors: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    vectors = np.asarray(vectors, np.float64)
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), eps)


def normal_consistency(points_a, normals_a, points_b, normals_b) -> float:
    """Normal consistency (Occupancy Networks, Mescheder et al. 2019), in [0, 1], higher is better.

        NC = 0.5 * ( mean_{a} |<n_a, n_{nn_B(a)}>| + mean_{b} |<n_b, n_{nn_A(b)}>| ),

    where nn_B(a) is the point of B nearest to a (cKDTree, Euclidean) and the dot product is
    taken in ABSOLUTE value, so flipped (inward) normals score the same as outward ones. Normals
    are renormalised to unit length first.
    """
    a, b = _points(points_a), _points(points_b)
    na, nb = _unit(normals_a), _unit(normals_b)
    if na.shape != a.shape or nb.shape != b.shape:
        raise ValueError("normals must have the same shape as their points")
    _, ia = cKDTree(b).query(a, k=1)
    _, ib = cKDTree(a).query(b, k=1)
    ab = np.abs(np.sum(na * nb[ia], axis=1))
    ba = np.abs(np.sum(nb * na[ib], axis=1))
    return float(0.5 * (ab.mean() + ba.mean()))


def _inside(mesh: trimesh.Trimesh, queries: np.ndarray) -> np.ndarray:
    import igl
    vertices = np.ascontiguousarray(mesh.vertices, np.float64)
    faces = np.ascontiguousarray(mesh.faces, np.int64)
    return igl.fast_winding_number(vertices, faces, queries) > 0.5


def volumetric_iou(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh, count: int = 100000,
                   seed: int = 0) -> float:
    """Volumetric intersection over union, |A n B| / |A u B|, estimated by Monte Carlo.

    `count` points are drawn uniformly (numpy.random.default_rng(seed)) in the axis-aligned box
    spanning both meshes' bounding boxes. A point is inside a mesh when its generalised winding
    number (igl.fast_winding_number, Jacobson et al. 2013 / Barill et al. 2018) exceeds 0.5, so
    open, non-watertight meshes (scans, marching-cubes output with holes) have a well-defined
    interior; faces must be wound outward (an inside-out mesh has winding number -1 and is empty).
    Returns NaN when no sample lies in either mesh.
    """
    lo = np.minimum(mesh_a.bounds[0], mesh_b.bounds[0])
    hi = np.maximum(mesh_a.bounds[1], mesh_b.bounds[1])
    rng = np.random.default_rng(seed)
    queries = np.ascontiguousarray(lo + rng.random((count, 3)) * (hi - lo), np.float64)
    in_a, in_b = _inside(mesh_a, queries), _inside(mesh_b, queries)
    union = np.count_nonzero(in_a | in_b)
    if union == 0:
        return float("nan")
    return float(np.count_nonzero(in_a & in_b) / union)


def kabsch(source, target) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform (rotation + translation, NO scale) mapping source onto target.

    Closed form of Kabsch (1976) / Umeyama (1991) without scale, for corresponding rows:
    minimises sum |R s_i + t - t_i|^2. With H = (S - mean S)^T (T - mean T) = U diag(s) V^T,
    R = V diag(1, 1, sign det(V U^T)) U^T, so R is always a proper rotation (det R = +1, never a
    reflection), and t = mean T - R mean S. Returns R (3, 3) and t (3,).
    """
    s, t = _points(source), _points(target)
    if s.shape != t.shape:
        raise ValueError("source and target must correspond row by row")
    mu_s, mu_t = s.mean(axis=0), t.mean(axis=0)
    h = (s - mu_s).T @ (t - mu_t)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    d = 1.0 if d == 0 else d
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rotation, mu_t - rotation @ mu_s


def apply_rigid(points, rotation, translation) -> np.ndarray:
    """points @ R^T + t: the rigid transform x -> R x + t applied to each row of an (N, 3) array."""
    return np.asarray(points, np.float64) @ np.asarray(rotation, np.float64).T + np.asarray(translation, np.float64)


def rigid_icp(source_points, target_points, iterations: int = 50, tolerance: float = 1e-7,
              initial: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Rigid point-to-point ICP (Besl & McKay 1992): aligns source onto target, no scale.

    Starting from `initial` = (R, t) (identity by default), each iteration pairs every
    transformed source point with its nearest target point (cKDTree) and re-solves the whole
    transform in closed form with `kabsch` (reflection-safe, no scale) from the original source
    points to their matches. Stops after `iterations` or when the RMSE of the correspondences
    changes by less than `tolerance`. Returns (R, t, rmse) with target ~ apply_rigid(source, R, t)
    and rmse = sqrt(mean nearest-neighbour squared distance) of the aligned source to the target
    under the returned transform (scene units).
    """
    source, target = _points(source_points), _points(target_points)
    tree = cKDTree(target)
    if initial is None:
        rotation, translation = np.eye(3), np.zeros(3)
    else:
        rotation, translation = np.asarray(initial[0], np.float64), np.asarray(initial[1], np.float64)
    previous = math.inf
    for _ in range(iterations):
        distance, index = tree.query(apply_rigid(source, rotation, translation), k=1)
        rmse = float(np.sqrt(np.mean(distance ** 2)))
        if abs(previous - rmse) < tolerance:
            break
        previous = rmse
        rotation, translation = kabsch(source, target[index])
    distance, _ = tree.query(apply_rigid(source, rotation, translation), k=1)
    return rotation, translation, float(np.sqrt(np.mean(distance ** 2)))


# ----------------------------------------------------------------------------------------------
# Image metrics
# ----------------------------------------------------------------------------------------------

def _image_pair(pred, target) -> tuple[np.ndarray, np.ndarray]:
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.shape != target.shape:
        raise ValueError(f"shape mismatch {pred.shape} vs {target.shape}")
    return pred, target


def _pixel_mask(mask, shape) -> np.ndarray:
    """(H, W) boolean mask; None = every pixel. Raises on an empty mask."""
    if mask is None:
        return np.ones(shape[:2], bool)
    mask = np.asarray(mask)
    if mask.ndim == 3 and mask.shape[-1] == 1:
        mask = mask[..., 0]
    if mask.shape != tuple(shape[:2]):
        raise ValueError(f"mask shape {mask.shape} does not match image {shape[:2]}")
    mask = mask > 0
    if not mask.any():
        raise ValueError("mask selects no pixels")
    return mask


def psnr(pred, target, mask=None, data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB: 10 log10(data_range^2 / MSE).

    MSE is the mean squared error over the masked pixels (mask (H, W) nonzero; None = all) and
    all their channels. data_range is the span of the signal (1 for linear [0, 1] albedo/colour,
    2 for [-1, 1] normals). Returns +inf when pred and target are identical on the mask.
    """
    pred, target = _image_pair(pred, target)
    keep = _pixel_mask(mask, pred.shape)
    mse = float(np.mean((pred[keep] - target[keep]) ** 2))
    if mse == 0.0:
        return math.inf
    return float(10.0 * np.log10(data_range ** 2 / mse))


def ssim(pred, target, data_range: float = 1.0, mask=None) -> float:
    """Structural similarity (Wang et al. 2004), via skimage.metrics.structural_similarity.

    Settings pinned to the original paper's: an 11x11 Gaussian window with sigma = 1.5
    (gaussian_weights=True, sigma=1.5, skimage's truncate 3.5), population (biased) covariances
    (use_sample_covariance=False), K1 = 0.01, K2 = 0.03 with the EXPLICIT data_range (so
    C1 = (0.01 L)^2, C2 = (0.03 L)^2; 1 for [0, 1] images, 2 for [-1, 1] normals). Colour images
    are (H, W, C) with channel_axis=-1 (SSIM per channel, then averaged); (H, W) greyscale works
    too. Images need H, W >= 11. Without a mask: skimage's mean SSIM (the map mean with the
    window-radius border cropped). With a mask (H, W): the full SSIM map (full=True) averaged
    over the masked pixels and all channels; windows still see the unmasked neighbourhood.
    """
    from skimage.metrics import structural_similarity

    pred, target = _image_pair(pred, target)
    channel_axis = -1 if pred.ndim == 3 else None
    mean, full = structural_similarity(pred, target, data_range=data_range, channel_axis=channel_axis,
                                       gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                       full=True)
    if mask is None:
        return float(mean)
    keep = _pixel_mask(mask, pred.shape)
    return float(np.mean(full[keep]))


def angular_error_deg(pred_normals, target_normals, mask=None) -> float:
    """Mean angle in degrees between predicted and target normals over masked pixels.

    Per pixel: degrees(arccos(clip(<n_pred, n_target>, -1, 1))), both vectors renormalised to unit
    length first (they are unit camera-frame normals by convention; renormalising absorbs
    half-precision drift). Averaged over the pixels where mask (H, W) is nonzero; None = all.
    Range [0, 180]; not the absolute dot product, so a flipped normal scores 180.
    """
    pred, target = _image_pair(pred_normals, target_normals)
    keep = _pixel_mask(mask, pred.shape)
    cosine = np.clip(np.sum(_unit(pred[keep]) * _unit(target[keep]), axis=-1), -1.0, 1.0)
    return float(np.degrees(np.arccos(cosine)).mean())


_LPIPS_BACKBONE = {"alex": "AlexNet_Weights", "vgg": "VGG16_Weights", "squeeze": "SqueezeNet1_1_Weights"}


def _lpips_unavailable(net: str) -> tuple[str | None, dict]:
    """Why LPIPS cannot run offline (None if it can), checked without importing lpips or downloading."""
    if net not in _LPIPS_BACKBONE:
        return f"unknown LPIPS backbone {net!r}", {}
    if importlib.util.find_spec("lpips") is None:
        return "the `lpips` package is not installed", {}
    if importlib.util.find_spec("torchvision") is None:
        return "torchvision (LPIPS backbone networks) is not installed", {}
    package = Path(importlib.util.find_spec("lpips").origin).parent
    linear = package / "weights" / "v0.1" / f"{net}.pth"
    if not linear.is_file():
        return f"LPIPS linear-layer weights not found at {linear}", {}
    import torch
    import torchvision.models as models

    weights = getattr(models, _LPIPS_BACKBONE[net]).IMAGENET1K_V1
    backbone = Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(weights.url)
    if not backbone.is_file():
        return f"LPIPS backbone weights not in the torch hub cache ({backbone}); not downloading", {}
    return None, {}


def lpips_or_none(pred, target, net: str = "alex", value_range: tuple[float, float] = (0.0, 1.0)):
    """LPIPS (Zhang et al. 2018, v0.1, `net` backbone) between two (H, W, 3) images, or None.

    Returns (value, None) when the `lpips` package, torchvision and both weight files (the
    package's linear layers and the backbone's ImageNet weights in the torch hub cache) are
    present locally; otherwise (None, reason). It never downloads and never substitutes a
    number. Images are mapped linearly from value_range to LPIPS's [-1, 1] input ((0, 1) for
    albedo/colour, (-1, 1) for normals).
    """
    reason, _ = _lpips_unavailable(net)
    if reason is not None:
        return None, reason
    import lpips
    import torch

    pred, target = _image_pair(pred, target)
    lo, hi = value_range

    def tensor(image):
        scaled = 2.0 * (image - lo) / (hi - lo) - 1.0
        return torch.from_numpy(np.ascontiguousarray(scaled.transpose(2, 0, 1)[None], np.float32))

    model = lpips.LPIPS(net=net, verbose=False).eval()
    with torch.no_grad():
        value = model(tensor(pred), tensor(target))
    return float(value.item()), None


# ----------------------------------------------------------------------------------------------
# Aggregation over samples
# ----------------------------------------------------------------------------------------------

def summarise(values_per_sample, higher_is_better: bool) -> dict:
    """Best-of-N and mean +- std of one metric over the N samples drawn for one test image.

    best = max (higher_is_better) or min of the values, as the paper's best-of-N tables; mean is
    the arithmetic mean; std the population standard deviation (numpy ddof=0) of the values.
    Returns dict(best=..., mean=..., std=..., n=N).
    """
    values = np.asarray(list(values_per_sample), np.float64)
    if values.ndim != 1 or len(values) == 0:
        raise ValueError("need a non-empty list of per-sample values")
    best = values.max() if higher_is_better else values.min()
    return dict(best=float(best), mean=float(values.mean()), std=float(values.std(ddof=0)), n=int(len(values)))
