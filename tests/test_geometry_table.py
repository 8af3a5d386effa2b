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


def test_variants_train_in_pairs_and_evaluate_one_at_a_time(tmp_path, monkeypatch):
    """The schedule: default alone; then each pair trains side by side (--train-only, both started
    before either is waited for) and the two evaluations run one after the other."""
    events = []

    class FakeProcess:
        def __init__(self, args, **kwargs):
            events.append(("start", args[args.index("--out") + 1].rsplit("/", 1)[-1], "--train-only" in args))

        def wait(self):
            events.append(("wait",))
            return 0

    def fake_run(args, **kwargs):
        events.append(("run", args[args.index("--out") + 1].rsplit("/", 1)[-1], "--train-only" in args))
        return type("Done", (), {"returncode": 0})()

    monkeypatch.setattr(geometry_table.subprocess, "Popen", FakeProcess)
    monkeypatch.setattr(geometry_table.subprocess, "run", fake_run)
    geometry_table.run_variants(tmp_path, "ci", ["default", "first_wave", "depth_scale", "min_snr"])
    assert events == [("run", "default", False),
                      ("start", "first_wave", True), ("start", "depth_scale", True), ("wait",), ("wait",),
                      ("run", "first_wave", False), ("run", "depth_scale", False),
                      ("start", "min_snr", True), ("wait",), ("run", "min_snr", False)]
