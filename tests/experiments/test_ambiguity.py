"""The CI-sized ambiguity miniature (experiments/ambiguity.py --preset ci): the whole experiment end
to end at an 800-step budget, asserting what that budget shows on every seed of its study
(docs/ambiguity.md, "The CI version", has the study, the machine and the margins).

Asserted:
- the four test inputs agree on everything the model sees (mask, front maps) while their backs
  differ: exact by construction;
- the instrument's controls read what they must (copy 1, ignore 0, depth-only copy: depth 1,
  normals 0, colour 0) on this run's own people, pairs and draws: exact by construction;
- h's x0_bar and the rendered surface follow the backpack's depth in x_t: depth gains at t = 100
  at least MIN_DEPTH_GAIN (x0_bar; seen 0.36 and 0.47 on the study's two seeds) and
  MIN_SURFACE_DEPTH_GAIN (surface; seen 0.39 and 0.33), about half of the smallest seen;
- final only is at least MIN_SPEEDUP times faster per sample than render every step and its
  back-albedo error to the nearest mode at most ALBEDO_TOLERANCE above every step's.
Reported, not asserted, because 800 steps do not show it on any seed of the study: that the
generator follows the back colour (gains 0.014, -0.003) and that samples cover both colour modes
(none near either); that is the full preset's claim.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import claims

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 2400                    # 468 s beside one busy process on a 2-core EPYC (docs/ambiguity.md)
MIN_SPEEDUP = 5.0
ALBEDO_TOLERANCE = 0.05             # RMSE in albedo units ([0, 1])
MIN_DEPTH_GAIN = 0.2
MIN_SURFACE_DEPTH_GAIN = 0.15


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("ambiguity")
    run = subprocess.run([sys.executable, "-m", "experiments.ambiguity", "--preset", "ci", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
    for name in ("samples_back.png", "variance_surface.png", "variance_generated.png", "mode_scatter_surface.png",
                 "mode_scatter_generated.png"):
        assert (out / "figures" / name).stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "Mode coverage" in report and "Gains: does the denoiser follow" in report and "Per test input" in report
    results = json.loads((out / "results.json").read_text())
    assert set(results["per_input"]) == {"surface", "generated"}
    return results


@pytest.fixture(scope="module")
def figures(results) -> dict:
    values = claims.figures(results)
    assert all(math.isfinite(v) for v in values.values()), values
    return values


@pytest.mark.slow
def test_inputs_carry_no_information_about_the_back(results):
    check = results["ambiguity"]
    assert check["masks_identical"] and check["front_maps_max_abs_difference"] == 0.0
    assert min(check["back_rms_between_modes"].values()) > 0.05   # while the backs do differ


@pytest.mark.slow
def test_the_instruments_controls_read_one_zero_and_depth_only(results):
    gains = results["gains"]
    assert gains["control_problems"] == []
    assert gains["copy_depth"]["type"]["depth"]["100"] == pytest.approx(1.0, abs=1e-3)
    assert gains["copy_depth"]["person"]["colour"]["300"] == pytest.approx(0.0, abs=1e-3)


@pytest.mark.slow
def test_generator_and_surface_follow_the_backpacks_depth_in_x_t(figures):
    assert figures["gain_generated_depth"] >= MIN_DEPTH_GAIN, figures
    assert figures["gain_surface_depth"] >= MIN_SURFACE_DEPTH_GAIN, figures


@pytest.mark.slow
def test_final_only_is_much_faster_and_keeps_the_back_albedo(figures):
    assert figures["speedup_final_only"] >= MIN_SPEEDUP, figures
    assert figures["final_minus_every_back_albedo_rmse"] <= ALBEDO_TOLERANCE, figures
