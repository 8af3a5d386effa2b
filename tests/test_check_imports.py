"""scripts/check_imports.py: its counts on graphs with known answers, then on the tree itself."""
import importlib.util
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("check_imports", ROOT / "scripts" / "check_imports.py")
check = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check)


def graph(*edges):
    g = nx.DiGraph()
    g.add_edges_from(edges)
    return g


def test_a_circle_and_an_upward_import_are_counted_once_each():
    g = graph(("model.diffhuman", "model.losses"), ("model.losses", "model.diffhuman"),    # a circle
              ("dataprep.checks.verify", "dataprep.render.points"),                        # upward
              ("dataprep.render.points", "dataprep.format.schema"))                        # fine
    assert check.circles(g) == [["model.diffhuman", "model.losses"]]
    assert check.against_the_floors(g) == [
        "dataprep.checks.verify (floor 2) imports dataprep.render.points (floor 3): upward"]


def test_groups_on_one_floor_may_not_import_each_other_but_a_group_may_import_itself():
    g = graph(("model.data", "dataprep.inputs.scans"), ("dataprep.inputs.scans", "dataprep.inputs.scan"),
              ("dataprep.cli", "dataprep.render.cameras"))
    assert check.against_the_floors(g) == [
        "model.data imports dataprep.inputs.scans: model and dataprep.inputs share floor 2"]
    assert check.circles(g) == []


def test_the_tree_has_no_circle_and_no_import_against_the_floors():
    g = check.import_graph()
    assert g.has_edge("pipeline.cli", "pipeline.demo")       # a lazy import inside a function is seen
    assert g.has_edge("model.normalise", "dataprep.format.schema")
    assert not g.has_edge("model.losses", "model.diffhuman")  # type-checking only: never runs
    assert check.circles(g) == []
    assert check.against_the_floors(g) == []
