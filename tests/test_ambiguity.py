"""The CI-sized ambiguity miniature (issue 6, experiments/ambiguity.py --preset ci): the paper's
qualitative claims, asserted on data that is ambiguous by construction.

What is asserted, on the colour factor (blue vs red back) of h's generated observation sets
x0_bar (the quantity of the paper's diversity heat-maps), with thresholds stated once here and
explained in docs/ambiguity.md:
- both colour modes are sampled, and at most MAX_INVALID of the samples lie between them
  (colour coordinate more than 0.25 from both modes, experiments/modes.py);
- the deterministic baseline's back is nearer the per-pixel mean of the modes than any mode,
  with its colour coordinate within 0.25 of the mean (0.5), for every test input;
- the per-pixel variance over samples is at least MIN_VARIANCE_RATIO times larger on the back
  than on the front (all layers; a collapsed model has both near 0 and a ratio near 1);
- final only is at least MIN_SPEEDUP times faster per sample than render every step, and its
  back-albedo error (to the nearest mode) is at most ALBEDO_TOLERANCE above every step's.
Not asserted, because it did not reproduce at any budget we ran (docs/ambiguity.md): the
geometry factor (backpack or not), hence the coverage of all four modes.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.modes import TOLERANCE

ROOT = Path(__file__).resolve().parents[1]
KIND = "generated"             # h's x0_bar; results.json also holds "surface" (see docs/ambiguity.md)
MAX_INVALID = 0.25
MIN_VARIANCE_RATIO = 10.0
MIN_SPEEDUP = 5.0
ALBEDO_TOLERANCE = 0.05       # RMSE in albedo units ([0, 1])


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("ambiguity")
    run = subprocess.run([sys.executable, "-m", "experiments.ambiguity", "--preset", "ci", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
    for name in ("samples_back.png", "variance_surface.png", "variance_generated.png", "mode_scatter_surface.png",
                 "mode_scatter_generated.png"):
        assert (out / "figures" / name).stat().st_size > 0
    assert "Mode coverage" in (out / "report.md").read_text()
    return json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_inputs_carry_no_information_about_the_back(results):
    check = results["ambiguity"]
    assert check["masks_identical"] and check["front_maps_max_abs_difference"] == 0.0
    assert min(check["back_rms_between_modes"].values()) > 0.05   # while the backs do differ


@pytest.mark.slow
def test_diffusion_samples_both_colour_modes_and_not_in_between(results):
    samples = [s[KIND]["lambda"]["colour"] for case in results["diffusion"].values() for s in case["samples"]]
    near_blue = sum(abs(v) <= TOLERANCE for v in samples)
    near_red = sum(abs(v - 1.0) <= TOLERANCE for v in samples)
    in_between = len(samples) - near_blue - near_red
    assert near_blue > 0 and near_red > 0, samples
    assert in_between <= MAX_INVALID * len(samples), samples


@pytest.mark.slow
def test_deterministic_baseline_falls_back_to_the_mean(results):
    for case, entry in results["deterministic"].items():
        entry = entry[KIND]
        assert entry["mean_rmse"] < entry["nearest_rmse"], (case, entry)
        assert abs(entry["lambda"]["colour"] - 0.5) <= TOLERANCE, (case, entry)


@pytest.mark.slow
def test_samples_vary_more_on_the_back_than_on_the_front(results):
    variance = results["summary"][KIND]["variance"]["all"]
    assert variance["back"] >= MIN_VARIANCE_RATIO * variance["front"], variance


@pytest.mark.slow
def test_final_only_is_much_faster_and_keeps_the_back_albedo(results):
    strategies = results["strategies"]
    assert strategies["speedup_final_only_vs_every_step"] >= MIN_SPEEDUP, strategies
    final, every = strategies["final only"], strategies["every step"]
    assert final["back_albedo_rmse_nearest_mode"] <= every["back_albedo_rmse_nearest_mode"] + ALBEDO_TOLERANCE, strategies
