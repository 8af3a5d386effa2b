"""The import structure, counted: circles of modules that import each other, and imports that run
against the floor order below. Prints both counts and every offender; exits 1 unless both are 0.

    .venv/bin/python scripts/check_imports.py

The graph is grimp's (every import statement, a function's lazy ones included; imports under
``if TYPE_CHECKING:`` are left out, they never run); circles are its strongly connected
components (networkx). A module may import its own group and any group on a lower floor;
groups that share a floor may not import each other. docs/layout.md draws the same floors.
"""
from __future__ import annotations

import sys
from pathlib import Path

import grimp
import networkx as nx

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dataprep", "model", "pipeline", "experiments")

# Floors from the ground up; each is a tuple of groups (module prefixes).
FLOORS = (
    ("dataprep.format", "dataprep.variant"),                         # the on-disk contract; which Mitsuba
    ("dataprep.inputs", "dataprep.synth", "dataprep.checks", "model"),  # scans and HDRIs; checks; the model reads the format only
    ("dataprep.render",),                                             # one example
    ("dataprep.jobs",),                                               # many examples, resumable
    ("dataprep.cli",),
    ("pipeline",),                                                    # spans dataprep and model
    ("experiments",),
)


def group_of(module: str) -> tuple[int, str]:
    """(floor, group) of a module: the longest group prefix it falls under."""
    matches = [(len(group), floor, group) for floor, groups in enumerate(FLOORS, 1) for group in groups
               if module == group or module.startswith(group + ".")]
    if not matches:
        raise SystemExit(f"check_imports: {module} is on no floor; add its group to FLOORS")
    _, floor, group = max(matches)
    return floor, group


def import_graph() -> nx.DiGraph:
    sys.path.insert(0, str(ROOT))
    graph = grimp.build_graph(*PACKAGES, include_external_packages=False, exclude_type_checking_imports=True)
    edges = nx.DiGraph()
    for importer in graph.modules:
        edges.add_node(importer)
        for imported in graph.find_modules_directly_imported_by(importer):
            edges.add_edge(importer, imported)
    return edges


def circles(graph: nx.DiGraph) -> list[list[str]]:
    return [sorted(c) for c in nx.strongly_connected_components(graph) if len(c) > 1]


def against_the_floors(graph: nx.DiGraph) -> list[str]:
    offences = []
    for importer, imported in sorted(graph.edges):
        (floor_a, group_a), (floor_b, group_b) = group_of(importer), group_of(imported)
        if floor_b > floor_a:
            offences.append(f"{importer} (floor {floor_a}) imports {imported} (floor {floor_b}): upward")
        elif floor_b == floor_a and group_a != group_b:
            offences.append(f"{importer} imports {imported}: {group_a} and {group_b} share floor {floor_a}")
    return offences


def main() -> int:
    graph = import_graph()
    found, offences = circles(graph), against_the_floors(graph)
    for circle in found:
        print("circle: " + " <-> ".join(circle))
    for offence in offences:
        print("against the floors: " + offence)
    print(f"check_imports: {graph.number_of_nodes()} modules, {graph.number_of_edges()} imports; "
          f"{len(found)} circles, {len(offences)} against the floor order")
    return 0 if not found and not offences else 1


if __name__ == "__main__":
    sys.exit(main())
