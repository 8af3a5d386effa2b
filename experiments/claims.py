"""The figures the ambiguity claims are judged by, computed from one results.json in one place, so
that tests/experiments/test_ambiguity.py, the seed study (experiments/seed_spread.py) and docs/ambiguity.md read
the same numbers. docs/ambiguity.md explains each one.

For each of the two observation sets of a sample (KINDS: the rendered surface, i.e. the 3D sample,
and h's generated x0_bar):
- per test input, the fraction of its samples near each end of each factor (both colours, both
  shapes; ``min_side_*`` is the smallest over inputs and ends) and the fraction valid (near a mode
  on both factors);
- the back / front variance ratio over samples (all layers);
- the deterministic ablation's worst distance of either coordinate from the mean of the modes (0.5);
and, once per run: the gains at t = 100 (experiments.gains, person swap) and the render strategies.
"""
from __future__ import annotations

from . import modes

KINDS = ("surface", "generated")
GAIN_T = "100"


def colour_coordinates(results: dict, kind: str) -> list[float]:
    """Every diffusion sample's colour coordinate (0 = blue mode, 1 = red mode), all test inputs."""
    return [s[kind]["lambda"]["colour"] for case in results["diffusion"].values() for s in case["samples"]]


def _kind_figures(results: dict, kind: str) -> dict[str, float]:
    block = results["per_input"][kind]
    samples = [s[kind] for case in results["diffusion"].values() for s in case["samples"]]
    variance = results["summary"][kind]["variance"]["all"]
    out = {f"{kind}_min_side_colour": block["min_colour_side"], f"{kind}_min_side_shape": block["min_shape_side"],
           f"{kind}_valid": sum(s["mode"] is not None for s in samples) / len(samples),
           f"{kind}_variance_ratio": variance["back"] / variance["front"]}
    deterministic = [entry[kind]["lambda"] for entry in results["deterministic"].values()]
    if deterministic:
        out[f"{kind}_deterministic_offset_colour"] = max(abs(d["colour"] - 0.5) for d in deterministic)
        out[f"{kind}_deterministic_offset_shape"] = max(abs(d["shape"] - 0.5) for d in deterministic)
    return out


def figures(results: dict) -> dict[str, float]:
    out: dict[str, float] = {}
    for denoiser in ("generated", "surface"):
        measured = results["gains"][denoiser]["person"]
        for kind in ("depth", "normals", "colour"):
            out[f"gain_{denoiser}_{kind}"] = measured[kind][GAIN_T]
    for kind in KINDS:
        out.update(_kind_figures(results, kind))
    colours = colour_coordinates(results, "generated")
    out["generated_near_blue"] = sum(abs(v) <= modes.TOLERANCE for v in colours) / len(colours)
    out["generated_near_red"] = sum(abs(v - 1.0) <= modes.TOLERANCE for v in colours) / len(colours)
    strategies = results.get("strategies")
    if strategies is not None:
        out["speedup_final_only"] = strategies["speedup_final_only_vs_every_step"]
        out["final_minus_every_back_albedo_rmse"] = (strategies["final only"]["back_albedo_rmse_nearest_mode"]
                                                     - strategies["every step"]["back_albedo_rmse_nearest_mode"])
    return out


# The full preset's targets (issue 24): figure -> (comparison, threshold).
TARGETS = {
    "gain_generated_depth": (">=", 0.8), "gain_generated_colour": (">=", 0.8),
    "surface_min_side_colour": (">=", 0.25), "surface_min_side_shape": (">=", 0.25),
    "generated_min_side_colour": (">=", 0.25), "generated_min_side_shape": (">=", 0.25),
    "surface_valid": (">=", 0.75), "generated_valid": (">=", 0.75),
    "surface_deterministic_offset_colour": ("<=", modes.TOLERANCE),
    "surface_deterministic_offset_shape": ("<=", modes.TOLERANCE),
    "generated_deterministic_offset_colour": ("<=", modes.TOLERANCE),
    "generated_deterministic_offset_shape": ("<=", modes.TOLERANCE),
    "surface_variance_ratio": (">=", 10.0),
}


def target_misses(values: dict[str, float]) -> list[str]:
    """The targets a run's figures miss, each with its value (a figure the run did not measure, such
    as the deterministic ablation's in a diffusion-only run, is named as not measured)."""
    misses = []
    for name, (op, threshold) in TARGETS.items():
        if name not in values:
            misses.append(f"{name} not measured")
            continue
        value = values[name]
        if not (value >= threshold if op == ">=" else value <= threshold):
            misses.append(f"{name} = {value:.3f} (target {op} {threshold})")
    return misses
