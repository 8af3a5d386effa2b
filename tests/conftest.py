"""Shared helpers for tests: analytic test objects as Scans, the shared assets folder, and shards
of the synthetic person rendered by a small job."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from dataprep.inputs.scan import Scan

ASSETS = Path(__file__).resolve().parents[2] / "shared" / "assets"


def synth_person_shards(root: Path, job: dict) -> Path:
    """Render the synthetic person (dataprep.synth.procedural) with a job spec dict into root/shards."""
    from dataprep.jobs.execute import run_job
    from dataprep.jobs.spec import parse_job
    from dataprep.synth.procedural import write_synth_inputs

    scans, hdris = write_synth_inputs(root / "inputs")
    assert run_job(parse_job(job), scans, hdris, root / "shards", workers=0, progress=False).ok
    return root / "shards"


@pytest.fixture
def assets() -> Path:
    if not ASSETS.is_dir():
        pytest.skip(f"shared assets not found at {ASSETS}")
    return ASSETS


def coloured_scan(mesh: trimesh.Trimesh, colours, scan_id: str = "test") -> Scan:
    """A Scan with per-vertex linear albedo: one colour for all, or an (V, 3) array."""
    colours = np.broadcast_to(np.asarray(colours, np.float32), (len(mesh.vertices), 3)).copy()
    return Scan(scan_id, Path(f"{scan_id}.ply"), np.asarray(mesh.vertices, np.float64),
                np.asarray(mesh.faces, np.int64), vertex_colors=colours)


def sphere(radius: float, centre=(0.0, 0.0, 0.0), subdivisions: int = 5) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(centre)
    return mesh


def flat_box(extents, transform=None) -> trimesh.Trimesh:
    """A box whose faces do not share vertices, so each face keeps its own flat normal."""
    mesh = trimesh.creation.box(extents=extents, transform=transform)
    mesh.unmerge_vertices()
    return mesh


def ray_sphere(origins, directions, centre, radius):
    """Closed-form near and far ray parameters (NaN where the line misses) and the discriminant."""
    oc = origins - np.asarray(centre)
    b = (directions * oc).sum(axis=1)
    disc = b * b - ((oc * oc).sum(axis=1) - radius * radius)
    root = np.sqrt(np.where(disc >= 0, disc, np.nan))
    return -b - root, -b + root, disc
