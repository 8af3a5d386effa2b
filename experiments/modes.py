"""Where a sampled back lies between the ambiguity experiment's four modes (pure numpy).

The four ambiguous people (dataprep.synth.procedural.write_ambiguous_scans) form a 2 x 2 design: back
colour (blue, red) x back shape (plain, backpack). Each factor gets a coordinate lambda that is
0 at one mode, 1 at the other and 0.5 at their mean: the least-squares position of the sample
along the line between the two modes' observations, over the pixels where they differ,

    lambda = <x - m0, m1 - m0>_R / |m1 - m0|^2_R

(colour: back albedo; shape: back depth). A sample is *valid* when both of its
coordinates are within TOLERANCE of 0 or 1 (near a mode, not in between: a blurry mean scores
0.5) and then matches the mode at the corner it is near. Everything here works on observation
sets channels last (H, W, 14) in *analysis units* and a boolean mask (H, W): the model's
normalised units with depth over ANALYSIS_DEPTH_SCALE_M (1 m, the first wave's normalisation;
``analysis_units`` converts), so that the coordinates of models trained with different
``observations.depth_scale_m`` compare (lambda itself does not depend on the unit; the distances do).

Why the shape coordinate is back depth alone: on the 32 px test views the backpack changes the
back depth on 22 of the 146 mask pixels, by 5.7-11 cm each, and the back normals mostly on the
silhouette's rim, where a pixel flips between the torso's side and the pack's. Joined into one
direction with depth over 1 m, the normals were 95% of |m1 - m0|^2 (the first instrument), so the
coordinate measured rim normals and barely saw the shape. Each type is now placed by its own mode
difference: ``REPORTED`` places the back normals along the same shape pairs, reported beside the
depth coordinate and not used to classify.
"""
from __future__ import annotations

import numpy as np

from model.normalise import ALBEDO, DEPTHS, NORMALS

MODES = ("plain_blue", "plain_red", "pack_blue", "pack_red")   # scan ids are back_<mode>
TOLERANCE = 0.25        # |lambda - 0| or |lambda - 1| at most this: a sample "matches" that side
DIFFERENCE = 0.05       # per-pixel L1 (normalised units) above which two modes differ there
BACK = np.r_[ALBEDO[1], NORMALS[1], DEPTHS[1]]
FRONT = np.r_[ALBEDO[0], NORMALS[0], DEPTHS[0]]
FACTORS = {  # factor -> (channels, mode pairs averaged into the "0" and "1" ends)
    "colour": (np.r_[ALBEDO[1]], (("plain_blue", "pack_blue"), ("plain_red", "pack_red"))),
    "shape": (np.r_[DEPTHS[1]], (("plain_blue", "plain_red"), ("pack_blue", "pack_red"))),
}
# Placed and reported, not used to classify: the back normals along the shape factor's pairs.
REPORTED = {"normals": (np.r_[NORMALS[1]], FACTORS["shape"][1])}
COORDINATES = {**FACTORS, **REPORTED}
FACTOR_VALUES = {"colour": ("blue", "red"), "shape": ("plain", "pack")}
ANALYSIS_DEPTH_SCALE_M = 1.0


def analysis_units(x: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Observation sets (..., 14) with depth in units of depth_scale_m -> depth in units of
    ANALYSIS_DEPTH_SCALE_M (depth is z - z_ref over the scale: rescaling is exact)."""
    out = np.array(x, dtype=np.float32, copy=True)
    for s in DEPTHS:
        out[..., s] *= depth_scale_m / ANALYSIS_DEPTH_SCALE_M
    return out


def factor_ends(modes: dict[str, np.ndarray], factor: str) -> tuple[np.ndarray, np.ndarray]:
    channels, (zero, one) = COORDINATES[factor]
    m0 = np.mean([modes[name][..., channels] for name in zero], axis=0)
    m1 = np.mean([modes[name][..., channels] for name in one], axis=0)
    return m0, m1


def factor_region(modes: dict[str, np.ndarray], mask: np.ndarray, factor: str) -> np.ndarray:
    """Pixels of the mask where the factor's two ends differ (L1 over its channels > DIFFERENCE)."""
    m0, m1 = factor_ends(modes, factor)
    return mask & (np.abs(m1 - m0).sum(-1) > DIFFERENCE)


def coordinate(x: np.ndarray, modes: dict[str, np.ndarray], mask: np.ndarray, factor: str) -> float:
    """lambda of one observation set x (H, W, 14) for one factor, or for a REPORTED type (see the
    module docstring)."""
    channels, _ = COORDINATES[factor]
    m0, m1 = factor_ends(modes, factor)
    region = factor_region(modes, mask, factor)
    if not region.any():
        raise ValueError(f"the modes do not differ in {factor} on any pixel of the mask")
    direction = (m1 - m0)[region]
    return float(((x[..., channels][region] - m0[region]) * direction).sum() / (direction ** 2).sum())


def side(value: float, tolerance: float = TOLERANCE) -> int | None:
    """0 or 1: the end of a factor a coordinate is within ``tolerance`` of; None in between or beyond."""
    if abs(value) <= tolerance:
        return 0
    if abs(value - 1.0) <= tolerance:
        return 1
    return None


def classify(coordinates: dict[str, float], tolerance: float = TOLERANCE) -> str | None:
    """The mode a sample matches ("plain_blue", ...), or None when any factor is in between or beyond."""
    sides = {factor: side(value, tolerance) for factor, value in coordinates.items()}
    if None in sides.values():
        return None
    return f"{FACTOR_VALUES['shape'][sides['shape']]}_{FACTOR_VALUES['colour'][sides['colour']]}"


def back_rmse(x: np.ndarray, target: np.ndarray, mask: np.ndarray) -> float:
    """Root mean square difference over the back channels (albedo, normals, depth) on the mask."""
    return float(np.sqrt(np.mean((x[..., BACK][mask] - target[..., BACK][mask]) ** 2)))


def distances(x: np.ndarray, modes: dict[str, np.ndarray], mask: np.ndarray) -> dict:
    """Back RMSE to each mode, to the nearest one and to the per-pixel mean of the modes."""
    to_modes = {name: back_rmse(x, modes[name], mask) for name in MODES}
    mean = np.mean([modes[name] for name in MODES], axis=0)
    nearest = min(to_modes, key=to_modes.get)
    return {"modes": to_modes, "nearest": nearest, "nearest_rmse": to_modes[nearest],
            "mean_rmse": back_rmse(x, mean, mask)}


def variance_ratio(samples: np.ndarray, mask: np.ndarray) -> dict:
    """Per-pixel variance over samples (N, H, W, 14), averaged over its channels and the mask,
    front and back, per layer kind and for all of them; ratio = back / front."""
    variance = samples.var(axis=0)
    out = {}
    for name, (front, back) in {"albedo": ALBEDO, "normal": NORMALS, "depth": DEPTHS,
                                "all": (FRONT, BACK)}.items():
        f, b = float(variance[..., front].mean(-1)[mask].mean()), float(variance[..., back].mean(-1)[mask].mean())
        out[name] = {"front": f, "back": b, "ratio": b / f if f > 0 else float("inf")}
    return out


def best_of_n(values: list[float], n: int, higher_is_better: bool) -> float:
    """The best of the first n values (the samples are ordered by seed, so N = 1, 5, 10 nest)."""
    head = values[:n]
    if len(head) < n:
        raise ValueError(f"best of {n} needs {n} samples, got {len(values)}")
    return float(max(head) if higher_is_better else min(head))
