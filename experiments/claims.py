"""The figures the CI-sized ambiguity test asserts on, computed from one results.json in one place,
so that tests/test_ambiguity.py and the seed study (experiments/seed_spread.py) read the same numbers.

Every figure is from h's generated observation sets x0_bar ("generated" in results.json), the
quantity of the paper's diversity heat-maps; docs/ambiguity.md explains each one.
"""
from __future__ import annotations

from . import modes

KIND = "generated"


def colour_coordinates(results: dict, kind: str = KIND) -> list[float]:
    """Every diffusion sample's colour coordinate (0 = blue mode, 1 = red mode), all test inputs."""
    return [s[kind]["lambda"]["colour"] for case in results["diffusion"].values() for s in case["samples"]]


def figures(results: dict, kind: str = KIND) -> dict[str, float]:
    colours = colour_coordinates(results, kind)
    near_blue = sum(abs(v) <= modes.TOLERANCE for v in colours) / len(colours)
    near_red = sum(abs(v - 1.0) <= modes.TOLERANCE for v in colours) / len(colours)
    deterministic = [entry[kind] for entry in results["deterministic"].values()]
    variance = results["summary"][kind]["variance"]["all"]
    strategies = results["strategies"]
    return {
        # diffusion commits to a colour mode: fractions of all samples near each mode, and between them
        "near_blue": near_blue,
        "near_red": near_red,
        "minority_mode": min(near_blue, near_red),
        "in_between": 1.0 - near_blue - near_red,
        # h's x0_bar follows the back colour that x_t carries (experiments.ambiguity.xt_response)
        **{f"xt_response_t{t}": row["response"] for t, row in results["xt_response"].items()},
        # the deterministic baseline falls back to the mean (worst test input of each)
        "deterministic_mean_minus_nearest_rmse": max(d["mean_rmse"] - d["nearest_rmse"] for d in deterministic),
        "deterministic_colour_offset_from_mean": max(abs(d["lambda"]["colour"] - 0.5) for d in deterministic),
        # samples vary more on the back than on the front (all layers)
        "variance_ratio_back_front": variance["back"] / variance["front"],
        # final only: speed and back albedo against render every step
        "speedup_final_only": strategies["speedup_final_only_vs_every_step"],
        "final_minus_every_back_albedo_rmse": (strategies["final only"]["back_albedo_rmse_nearest_mode"]
                                               - strategies["every step"]["back_albedo_rmse_nearest_mode"]),
    }
