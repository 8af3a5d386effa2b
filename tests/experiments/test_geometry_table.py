"""experiments/geometry_table.py: one row per variant, each cell read from the right field of a
run's gains.json (a hand-made one here, with distinct values so a swapped field shows), and the
schedule of its trainings."""
import json

from experiments import geometry_table
from experiments.ambiguity import model_configs, PRESETS


def _gains(depth, normals, normals_type, colour):
    measured = lambda n: {"depth": {"100": depth}, "normals": {"100": n}, "colour": {"100": colour}}  # noqa: E731
    return {"person": measured(normals), "type": measured(normals_type)}


RESULT = {"generated": _gains(0.71, 0.12, 0.01, 0.93), "surface": _gains(0.52, 0.55, 0.02, 0.81),
          "run": {"steps": 2000, "lr": 0.001, "s_per_step": 0.3312}}


def test_row_reads_every_cell_from_its_field():
    cells = geometry_table.row("low_t", RESULT)
    assert cells[:4] == ["`low_t`", geometry_table.VARIANTS["low_t"][1], "2000", "0.001"]
    assert cells[4:] == ["0.71", "0.12 / 0.01", "0.93", "0.52", "0.55 / 0.02", "0.81", "0.331"]


def test_table_lists_runs_in_order_and_names_the_missing(tmp_path):
    for name in ("default", "tiny"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "gains.json").write_text(json.dumps(RESULT))
    text = geometry_table.table(tmp_path)
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    assert [r.split(" | ")[0] for r in rows] == ["| `tiny`", "| `default`"]
    assert all(r.count(" | ") == len(geometry_table.HEADER) - 1 for r in rows)
    assert "Not run yet: no_clip, generate_x10, low_t, depth_0125, depth_01, depth_00625, depth_00625_w4." in text


def test_variants_train_in_pairs_after_the_one_that_renders(tmp_path, monkeypatch):
    events = []

    class FakeProcess:
        def __init__(self, args, **kwargs):
            events.append(("start", args[args.index("--out") + 1].rsplit("/", 1)[-1], "--data-from" in args))

        def wait(self):
            events.append(("wait",))
            return 0

    def fake_run(args, **kwargs):
        events.append(("run", args[args.index("--out") + 1].rsplit("/", 1)[-1], "--data-from" in args))

    monkeypatch.setattr(geometry_table.subprocess, "Popen", FakeProcess)
    monkeypatch.setattr(geometry_table.subprocess, "run", fake_run)
    geometry_table.train_variants(tmp_path, ["tiny", "no_clip", "low_t", "default"], "ci", 100, 1e-3)
    assert events == [("run", "tiny", False), ("start", "no_clip", True), ("start", "low_t", True), ("wait",),
                      ("wait",), ("start", "default", True), ("wait",)]


def test_each_variant_changes_what_it_says_and_the_tiny_row_is_the_tiny_config():
    preset = PRESETS["full"]
    tiny, default = model_configs(preset, "tiny")["diffusion"], model_configs(preset, "default")["diffusion"]
    assert (tiny.train.grad_clip, tiny.diffusion.low_t_fraction, tiny.observations.depth_scale_m) == (1.0, 0.0, 0.25)
    assert (default.train.grad_clip, default.diffusion.low_t_fraction) == (0.0, 0.5)
    depth = model_configs(preset, "depth_0125")["diffusion"]
    assert depth.observations.depth_scale_m == 0.125 and depth.train.grad_clip == 0.0
    assert model_configs(preset, "default")["deterministic"].diffusion.deterministic
