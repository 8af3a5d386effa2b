"""The shaded RGB image: path traced under the environment, background masked out."""
from __future__ import annotations

import math

import numpy as np

from dataprep.render.cameras import Camera
from dataprep.render.scene import RenderScene
from dataprep.variant import mitsuba

# Mitsuba samplers for the shaded RGB. "multijitter", the default, is correlated multi-jittered
# sampling (Kensler 2013): measured 2.4x less per-pixel noise than "independent" at the same spp
# and the same cost (0.039 vs 0.096 on CesiumMan at 256x256, 64 spp; Cycles' default gives 0.040),
# the noise of ~6x the samples (docs/performance.md). Mitsuba silently changes a multijitter
# sample count to a full grid (multijitter_count), so other counts are refused rather than
# mislabelled in the metadata; "independent" takes any spp.
SAMPLERS = ("multijitter", "independent")
DEFAULT_SAMPLER = "multijitter"


def multijitter_count(spp: int) -> int:
    """The sample count Mitsuba's multijitter actually takes for ``spp``: a grid of
    isqrt(spp) columns by as many rows as needed (mitsuba3 src/samplers/multijitter.cpp;
    tests/test_shade.py checks it against Mitsuba itself)."""
    columns = max(1, math.isqrt(spp))
    return columns * -(-spp // columns)


def check_sampler(sampler: str, spp: int) -> None:
    """ValueError unless ``sampler`` renders exactly ``spp`` samples per pixel."""
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler {sampler!r} is not one of {', '.join(SAMPLERS)}")
    if sampler == "multijitter" and multijitter_count(spp) != spp:
        below = next(n for n in range(spp, 0, -1) if multijitter_count(n) == n)
        above = next(n for n in range(spp, 4 * spp + 4) if multijitter_count(n) == n)
        raise ValueError(f"spp = {spp}: Mitsuba's multijitter sampler would take {multijitter_count(spp)} samples; "
                         f"use {below} or {above} (a full grid), or the \"independent\" sampler")


def shade(rs: RenderScene, camera: Camera, spp: int, seed: int) -> np.ndarray:
    """(H, W, 4) float32: linear radiance premultiplied by alpha, and alpha = covered fraction.

    ``seed`` drives Mitsuba's sampler; the same scene, camera, spp and seed give the same image.
    """
    mi = mitsuba()
    import drjit as dr

    check_sampler(rs.sampler, spp)
    rs.set_camera(camera)
    image = mi.render(rs.mi_scene, rs.params, spp=int(spp), seed=dr.opaque(mi.UInt32, int(seed) & 0xFFFFFFFF))
    return np.array(image, dtype=np.float32)
