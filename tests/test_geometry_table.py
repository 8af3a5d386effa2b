"""experiments/geometry_table.py: one row per hypothesis, each cell read from the right field of a
run's results.json (a hand-made one here, with distinct values so a swapped field shows)."""
import json

from experiments import geometry_table


def _summary(shape_valid, pack, colour_valid):
    return {"shape_valid_fraction": shape_valid, "shape_fraction_pack": pack, "colour_valid_fraction": colour_valid}


def _per_input(min_shape, min_colour, goal):
    return {"min_shape_side": min_shape, "min_colour_side": min_colour, "goal_met": goal, "inputs": {}}


RESULTS = {
    "summary": {"surface": _summary(0.11, 0.12, 0.13), "generated": _summary(0.21, 0.22, 0.23)},
    "per_input": {"surface": _per_input(0.14, 0.15, False), "generated": _per_input(0.26, 0.27, True)},
    "xt_response": {"100": {"response": 0.91, "shape_response": 0.31}, "300": {"response": 0.92, "shape_response": 0.32},
                    "500": {"response": 0.93, "shape_response": 0.33}},
    "best_of_n": {"surface": {"albedo_front_psnr": {"mean": 28.5}}},
    "seconds": {"training": {"diffusion": {"s_per_step": 0.2061}}},
}


def test_row_reads_every_cell_from_its_field():
    cells = geometry_table.row("min_snr", RESULTS)
    assert cells[0] == "`min_snr`" and cells[1] == geometry_table.VARIANTS["min_snr"][1]
    assert cells[2:8] == ["0.11", "0.12", "0.14", "0.13", "0.15", "no"]
    assert cells[8:14] == ["0.21", "0.22", "0.26", "0.23", "0.27", "yes"]
    assert cells[14:] == ["0.31 / 0.32 / 0.33", "0.91 / 0.92 / 0.93", "28.50", "0.206"]


def test_table_lists_runs_in_order_and_names_the_missing(tmp_path):
    for name in ("default", "first_wave"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(RESULTS))
    text = geometry_table.table(tmp_path)
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    assert [r.split(" | ")[0] for r in rows] == ["| `first_wave`", "| `default`"]
    header = text.splitlines()[0].count(" | ") + 1
    assert all(r.count(" | ") + 1 == header for r in rows)
    assert "Not run yet: depth_scale, type_average, min_snr, wide." in text
