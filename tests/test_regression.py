"""CI regression on the tiny synthetic scan: render_jobs/ci_tiny.toml (the fixed paths) and
render_jobs/ci_varied.toml (what ci_tiny switches off: orthographic camera, yaw/pitch/roll jitter,
random HDRI picks and rotations, exposure jitter, decimation) against the reference statistics in
tests/regression/<job>_reference.json: maps, points, every example's camera and lighting metadata,
and the manifest. A change of convention (a flipped axis, sRGB vs linear, another depth definition,
another draw) or of quality fails here and the message says which example, map and statistic
moved. Regenerate a reference only for an intended change, saying why in the commit:
`.venv/bin/python tests/regression/stats.py --write`."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from dataprep.checks.verify import verify_dataset

sys.path.insert(0, str(Path(__file__).parent / "regression"))
from stats import JOBS, job_stats, reference_path  # noqa: E402

# Per-map tolerances (absolute): geometry maps are deterministic surface samples.
TOLERANCE = {"albedo_front": 0.01, "albedo_back": 0.01, "normal_front": 0.02, "normal_back": 0.02,
             "depth_front": 0.005, "depth_back": 0.005}
# The shaded RGB carries Monte Carlo noise that may change with Dr.Jit/LLVM versions; its tolerance
# is relative to the view's own level (a back view is 5-20x darker than a front one, so an absolute
# tolerance that fits the front would let a dark view change by its whole value).
RGB_RELATIVE = 0.1
RGB_FLOOR = 1e-4
META_TOLERANCE = 1e-4      # the metadata are stored rounded to 5 decimals


def rgb_tolerance(expected) -> float:
    return RGB_RELATIVE * float(np.abs(np.asarray(expected, float)).max()) + RGB_FLOOR


def _compare(path: str, expected, got, tolerance: float, problems: list) -> None:
    expected, got = np.asarray(expected, float), np.asarray(got, float)
    if expected.shape != got.shape:
        problems.append(f"{path}: shape {got.shape}, reference {expected.shape}")
        return
    worst = np.abs(expected - got).max() if expected.size else 0.0
    if worst > tolerance:
        problems.append(f"{path}: off by {worst:.4g} > {tolerance:.4g} (now {np.round(got, 4).ravel()[:6].tolist()}, "
                        f"reference {np.round(expected, 4).ravel()[:6].tolist()})")


def compare_example(key: str, expected: dict, got: dict, problems: list) -> None:
    if abs(got["mask_area"] - expected["mask_area"]) > 0:
        problems.append(f"{key}.mask_area: {got['mask_area']} pixels, reference {expected['mask_area']}")
    if got["depth_order"] != 1.0:
        problems.append(f"{key}.depth_order: back in front of front at {1 - got['depth_order']:.1%} of pixels")
    for statistic in ("mean", "min", "max", "pooled"):
        for name, tolerance in TOLERANCE.items():
            _compare(f"{key}.{name}.{statistic}", expected["maps"][name][statistic],
                     got["maps"][name][statistic], tolerance, problems)
        reference_rgb = expected["maps"]["rgb"][statistic]
        _compare(f"{key}.rgb.{statistic}", reference_rgb, got["maps"]["rgb"][statistic], rgb_tolerance(reference_rgb),
                 problems)
    _compare(f"{key}.points.inside_fraction", expected["points"]["inside_fraction"],
             got["points"]["inside_fraction"], 0.02, problems)
    _compare(f"{key}.points.surface_albedo_mean", expected["points"]["surface_albedo_mean"],
             got["points"]["surface_albedo_mean"], 0.02, problems)
    for field in ("K", "cam_to_world", "view", "hdri_scale"):
        _compare(f"{key}.meta.{field}", expected["meta"][field], got["meta"][field], META_TOLERANCE, problems)
    for field in ("model", "hdri_id", "scan_faces"):
        if got["meta"][field] != expected["meta"][field]:
            problems.append(f"{key}.meta.{field}: {got['meta'][field]!r}, reference {expected['meta'][field]!r}")


@pytest.mark.parametrize("job", JOBS)
def test_job_matches_the_reference_statistics(job, tmp_path):
    reference = json.loads(reference_path(job).read_text())
    stats = job_stats(job, tmp_path)
    report = verify_dataset(tmp_path / "dataset")      # the project's own output is a valid dataset
    assert report.ok and not report.warnings, report.problems + report.warnings
    assert stats["manifest"] == reference["manifest"], f"{job}: the manifest changed"
    assert sorted(stats["examples"]) == sorted(reference["examples"]), f"{job}: the set of examples changed"
    problems = []
    for key, expected in reference["examples"].items():
        compare_example(f"{job}:{key}", expected, stats["examples"][key], problems)
    assert not problems, f"{job} changed:\n" + "\n".join(problems)


def test_the_varied_job_exercises_what_ci_tiny_switches_off():
    """ci_varied is only worth its time if its references really hold those paths (checked on the
    committed statistics, so a job edit that turned them off would fail here)."""
    examples = json.loads(reference_path("ci_varied").read_text())["examples"].values()
    metas = [e["meta"] for e in examples]
    assert {m["model"] for m in metas} == {"orthographic"}
    views = np.array([m["view"] for m in metas])      # yaw, pitch, roll, fov, rotation, ev
    assert (np.abs(views[:, 1]) > 0.1).all() and (np.abs(views[:, 2]) > 0.1).all()      # pitch and roll jitter
    assert len(set(np.round(views[:, 4], 3))) == len(metas) and (views[:, 5] != 0.5).all()   # random rotation, ev jitter
    assert all(m["scan_faces"] <= 8000 for m in metas)                                   # decimated
    tiny = [e["meta"] for e in json.loads(reference_path("ci_tiny").read_text())["examples"].values()]
    assert all(m["scan_faces"] > 8000 for m in tiny)                                     # ci_tiny keeps every face


def test_the_regression_notices_a_flipped_convention_and_a_dim_view_off_by_30_percent():
    # Guard against checks that cannot fail: mirror the reference's front normals in x; darken the
    # darkest view's RGB by 30% (half a stop), which the old absolute tolerance of 0.05 let through.
    reference = json.loads(reference_path("ci_tiny").read_text())["examples"]
    key = sorted(reference)[0]
    problems = []
    flipped = np.asarray(reference[key]["maps"]["normal_front"]["pooled"]) * [-1, 1, 1]
    _compare(f"{key}.normal_front.pooled", reference[key]["maps"]["normal_front"]["pooled"], flipped,
             TOLERANCE["normal_front"], problems)
    assert problems and "normal_front" in problems[0]
    dim = min(reference, key=lambda k: max(reference[k]["maps"]["rgb"]["mean"][:3]))
    mean = np.asarray(reference[dim]["maps"]["rgb"]["mean"])
    assert np.abs(0.3 * mean).max() < 0.05                                               # the old check's blind spot
    problems = []
    _compare(f"{dim}.rgb.mean", mean, 0.7 * mean, rgb_tolerance(mean), problems)
    assert problems and "rgb.mean" in problems[0]
