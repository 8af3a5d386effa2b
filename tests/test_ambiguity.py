"""The CI-sized ambiguity miniature (experiments/ambiguity.py --preset ci): the whole experiment
end to end at a 1,500-step budget, asserting only what that budget shows on every seed
(docs/ambiguity.md, "The CI version", has the study and the reasons).

Budget: 339-408 s per run on a 2-core Intel Xeon (the slower of the two machines CI has met),
alone, 6 seeds; 342-489 s inside three fresh-clone `.ci/run`s (the last on a slower spell of the
shared machine); 362 s inside the fresh-clone `.ci/run` after issue 16's changes (mask term +7% per
step; a niced training shared the machine). It runs under TIMEOUT_S, 2.5-3.5 times that.

Asserted, with thresholds set from the spread over those seeds (experiments.claims computes every
figure; `python -m experiments.seed_spread` regenerates the table):
- the four test inputs agree on everything the model sees (mask, front maps) while their backs
  differ: exact by construction, on every seed;
- final only is at least MIN_SPEEDUP times faster per sample than render every step (seen
  9.6x .. 14.2x) and its back-albedo error to the nearest mode at most ALBEDO_TOLERANCE above
  every step's (seen -0.007 .. +0.001).
Reported in results.json and report.md, not asserted, because the CI budget does not show them
on every seed:
- that DiffHuman's generator follows the back colour in x_t (response 0.82 on seed 0, 0.00-0.03
  on seeds 1-5, where it ignores x_t), hence that its samples cover both colour modes (seed 0:
  34% blue, 62% red; seeds 1-5: every sample between the modes) and vary more on the back than on
  the front (ratio 35 on seed 0, 0.65-1.26 on seeds 1-5);
- that the deterministic baseline falls back to the mean: on every seed it is nearer the mean
  than any mode and its colour coordinate within 0.25 of 0.5, but by as little as 0.021 in RMSE
  and 0.036 in the coordinate, which is no margin against a seventh seed or another CPU.
The full preset shows the colour claims (docs/ambiguity.md, Results). The geometry factor
(backpack or not) did not reproduce at any budget, nor with any change of the geometry table
(issue 16: depth over 0.25 m, per-type x0 losses, the mask term, min-SNR weighting; x_t shape
response 0.00 in every full run), so no geometry threshold is asserted here; stated before the
CI run of issue 16: the two thresholds above are unchanged.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import claims

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 1200
MIN_SPEEDUP = 5.0
ALBEDO_TOLERANCE = 0.05             # RMSE in albedo units ([0, 1])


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
    assert "Mode coverage" in report and "follow the back colour in x_t" in report and "Per test input" in report
    results = json.loads((out / "results.json").read_text())
    # The geometry diagnostics are reported (docs/ambiguity.md, geometry table), not asserted: the
    # full preset shows no shape response in any variant, so the CI budget cannot show one either.
    assert all(math.isfinite(row["shape_response"]) for row in results["xt_response"].values())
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
def test_final_only_is_much_faster_and_keeps_the_back_albedo(figures):
    assert figures["speedup_final_only"] >= MIN_SPEEDUP, figures
    assert figures["final_minus_every_back_albedo_rmse"] <= ALBEDO_TOLERANCE, figures
