"""The Mitsuba samplers the shaded RGB may use, and the check that a job's spp is one they honour."""
from __future__ import annotations

import math

# "multijitter" (correlated multi-jittered sampling, Kensler 2013) is the default: less noise than
# "independent" at the same spp and cost (docs/performance.md#peers-blender-cycles-and-trimesh--embreex-benchmarkspeerspy).
# Mitsuba silently changes a multijitter sample count to a full grid (multijitter_count), so other
# counts are refused rather than mislabelled in the metadata; "independent" takes any spp.
SAMPLERS = ("multijitter", "independent")
DEFAULT_SAMPLER = "multijitter"


def multijitter_count(spp: int) -> int:
    """The sample count Mitsuba's multijitter actually takes for ``spp``: a grid of
    isqrt(spp) columns by as many rows as needed (mitsuba3 src/samplers/multijitter.cpp;
    tests/dataprep/render/test_shade.py checks it against Mitsuba itself)."""
    columns = max(1, math.isqrt(spp))
    return columns * -(-spp // columns)


def check_sampler(sampler: str, spp: int | None = None) -> None:
    """ValueError unless ``sampler`` is known and, given ``spp``, renders exactly that many samples per pixel."""
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler {sampler!r} is not one of {', '.join(SAMPLERS)}")
    if spp is not None and sampler == "multijitter" and multijitter_count(spp) != spp:
        below = next(n for n in range(spp, 0, -1) if multijitter_count(n) == n)
        above = next(n for n in range(spp, 4 * spp + 4) if multijitter_count(n) == n)
        raise ValueError(f"spp = {spp}: Mitsuba's multijitter sampler would take {multijitter_count(spp)} samples; "
                         f"use {below} or {above} (a full grid), or the \"independent\" sampler")
