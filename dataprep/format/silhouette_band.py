"""Which pixels a band pass re-samples (dataprep.render.band): a fact of the format, shared by
the renderer that picks them and ``dataprep verify`` that recounts them (docs/format.md,
"Band-adaptive sampling")."""
from __future__ import annotations

import numpy as np


def distance_from_silhouette(mask: np.ndarray) -> np.ndarray:
    """(H, W) int: each pixel's chessboard distance to the nearest pixel whose centre misses the
    scan (0 where its own centre misses); pixels beyond the frame count as misses (a scan cut by
    the frame's edge has a silhouette there too)."""
    from scipy import ndimage  # here, not at import: it took ~0.14 s of every dataprep command's start

    return ndimage.distance_transform_cdt(np.pad(np.asarray(mask) > 0, 1), metric="chessboard")[1:-1, 1:-1]


def band_pixels(mask: np.ndarray, alpha: np.ndarray, width: int) -> np.ndarray:
    """Row-major flat indices (ascending, int64) of every covered pixel (a pixel-centre hit in
    ``mask`` (H, W), or ``alpha`` (H, W) > 0) within ``width`` pixels of a pixel whose centre
    misses the scan (``distance_from_silhouette``); a covered pixel whose own centre misses is at
    distance 0.

    A pure function of the stored ``mask`` and ``rgb.A``: the merge of a band pass cannot make a
    pixel's alpha 0 or non-zero where it was not, so the set is the same before and after it."""
    covered = (np.asarray(mask) > 0) | (np.asarray(alpha) > 0)
    return np.flatnonzero(covered & (distance_from_silhouette(mask) <= width))
