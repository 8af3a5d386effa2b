"""CI regression on the tiny synthetic scan: render_jobs/ci_tiny.toml against the reference
statistics committed in tests/regression/ci_tiny_reference.json. A change of convention
(a flipped axis, sRGB vs linear, another depth definition) or of quality fails here and the
message says which example, map and statistic moved. Regenerate the reference only for an
intended change: `.venv/bin/python tests/regression/stats.py --write`."""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent / "regression"))
from stats import REFERENCE, dataset_stats, render_ci_tiny  # noqa: E402

# Per-map tolerances (absolute): geometry maps are deterministic surface samples, the shaded
# RGB carries Monte Carlo noise that may change with Dr.Jit/LLVM versions.
TOLERANCE = {"albedo_front": 0.01, "albedo_back": 0.01, "normal_front": 0.02, "normal_back": 0.02,
             "depth_front": 0.005, "depth_back": 0.005, "rgb": 0.05}


def _compare(path: str, expected, got, tolerance: float, problems: list) -> None:
    expected, got = np.asarray(expected, float), np.asarray(got, float)
    if expected.shape != got.shape:
        problems.append(f"{path}: shape {got.shape}, reference {expected.shape}")
        return
    worst = np.abs(expected - got).max() if expected.size else 0.0
    if worst > tolerance:
        problems.append(f"{path}: off by {worst:.4g} > {tolerance} (now {np.round(got, 4).ravel()[:6].tolist()}, "
                        f"reference {np.round(expected, 4).ravel()[:6].tolist()})")


def test_ci_tiny_matches_the_reference_statistics(tmp_path):
    reference = json.loads(REFERENCE.read_text())
    stats = dataset_stats(render_ci_tiny(tmp_path))
    assert sorted(stats) == sorted(reference), "the set of examples changed"
    problems = []
    for key, expected in reference.items():
        got = stats[key]
        if abs(got["mask_area"] - expected["mask_area"]) > 0:
            problems.append(f"{key}.mask_area: {got['mask_area']} pixels, reference {expected['mask_area']}")
        if got["depth_order"] != 1.0:
            problems.append(f"{key}.depth_order: back in front of front at {1 - got['depth_order']:.1%} of pixels")
        for name, tolerance in TOLERANCE.items():
            for statistic in ("mean", "min", "max", "pooled"):
                _compare(f"{key}.{name}.{statistic}", expected["maps"][name][statistic],
                         got["maps"][name][statistic], tolerance, problems)
        _compare(f"{key}.points.inside_fraction", expected["points"]["inside_fraction"],
                 got["points"]["inside_fraction"], 0.02, problems)
        _compare(f"{key}.points.surface_albedo_mean", expected["points"]["surface_albedo_mean"],
                 got["points"]["surface_albedo_mean"], 0.02, problems)
    assert not problems, "ci_tiny changed:\n" + "\n".join(problems)


def test_the_regression_notices_a_flipped_convention(tmp_path):
    # Guard against a check that cannot fail: mirror the reference's front normals in x.
    reference = json.loads(REFERENCE.read_text())
    key = sorted(reference)[0]
    flipped = np.asarray(reference[key]["maps"]["normal_front"]["pooled"]) * [-1, 1, 1]
    problems = []
    _compare(f"{key}.normal_front.pooled", reference[key]["maps"]["normal_front"]["pooled"], flipped,
             TOLERANCE["normal_front"], problems)
    assert problems and "normal_front" in problems[0]
