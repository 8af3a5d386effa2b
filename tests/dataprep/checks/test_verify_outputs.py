"""`dataprep verify` passes on everything this project renders (issue 14, item 6).

One job over every bundled and synthetic scan (the shared assets spot and CesiumMan, the synthetic
person, a rigged GLB under a 0.01-scaled armature) and dataprep.synth.adversarial's meshes (a UV sphere
whose poles the front and back cameras look along, a grid-faced box, a thin two-sided sheet, a box
with 8 shared corners), at ci_tiny's 32 px and at 64 px: every example must pass verify's layer,
value, point and metadata checks with no problem and no warning. Before the watertight pass the
UV sphere alone failed it ("normal_back is not unit length where mask = 1", "depth_back <
depth_front") at both resolutions.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import ASSETS
from dataprep.synth.adversarial import write_adversarial_scans
from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.format.shards import read_shard
from dataprep.synth.procedural import write_synth_hdri, write_synth_person
from dataprep.checks.verify import verify_dataset
from conftest import _rigged, _write_glb

ROOT = Path(__file__).resolve().parents[3]
BUNDLED = ("spot", "CesiumMan")


@pytest.fixture(scope="module")
def scans(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("outputs") / "scans"
    write_adversarial_scans(root)
    write_synth_person(root / "synth_person", seed=0)
    for name in BUNDLED:
        if not (ASSETS / "scans" / name).is_dir():
            pytest.skip(f"shared assets not found at {ASSETS}")
        shutil.copytree(ASSETS / "scans" / name, root / name)
    (root / "rigged").mkdir()
    _write_glb(root / "rigged" / "rigged.glb", *_rigged()[:2])
    return root


@pytest.mark.parametrize("resolution, denoise", [
    (32, False), (64, False),
    pytest.param(64, True, marks=pytest.mark.skipif(importlib.util.find_spec("pyoidn") is None,
                                                    reason="pyoidn (x86-64 only) not installed here"))])
def test_verify_passes_on_every_output(scans, tmp_path, resolution, denoise):
    write_synth_hdri(tmp_path / "hdri" / "sky.exr", seed=0)
    job = load_job(ROOT / "render_jobs" / "ci_tiny.toml")
    job = dataclasses.replace(job, image=dataclasses.replace(job.image, resolution=resolution))
    if denoise:  # the denoised RGB and the raw one kept beside it (dataprep.render.denoise)
        job = dataclasses.replace(job, render=dataclasses.replace(job.render, denoise="oidn", keep_noisy=True))
    summary = run_job(job, scans, tmp_path / "hdri", tmp_path / "out", workers=0, progress=False)
    assert summary.ok, summary.failures
    scan_ids = sorted(p.name for p in scans.iterdir())
    assert summary.examples == 2 * len(scan_ids) == 2 * 8
    report = verify_dataset(tmp_path / "out")
    assert report.ok and not report.warnings, report.problems + report.warnings
    examples = [ex for path in sorted((tmp_path / "out").glob("shard-*.tar")) for ex in read_shard(path)]
    assert sorted({ex.meta["scan"]["id"] for ex in examples}) == scan_ids
    for ex in examples:          # verify's invariants, restated where a slipped ray would break them
        assert ("rgb_noisy" in ex.layers) == denoise and (ex.meta["render"]["denoise"] is not None) == denoise
        mask = ex.layers["mask"][..., 0] > 0
        assert mask.sum() > 0.05 * resolution ** 2, ex.key
        assert np.allclose(np.linalg.norm(ex.layers["normal_back"][mask], axis=-1), 1.0, atol=2e-3), ex.key
        assert (ex.layers["depth_back"][mask] >= ex.layers["depth_front"][mask] - 1e-6).all(), ex.key


def test_a_scan_that_cleaning_cuts_heavily_renders_with_a_warning(tmp_path):
    import json

    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.8)           # 1280 faces
    faces = np.concatenate([sphere.faces, sphere.faces[:40]])                 # 40 duplicates: 3.0%
    mesh = trimesh.Trimesh(sphere.vertices, faces, process=False,
                           vertex_colors=np.tile([200, 150, 100, 255], (len(sphere.vertices), 1)))
    (tmp_path / "scans" / "doubled").mkdir(parents=True)
    (tmp_path / "scans" / "doubled" / "doubled.ply").write_bytes(mesh.export(file_type="ply"))
    summary = run_job(load_job(ROOT / "render_jobs" / "ci_tiny.toml"), tmp_path / "scans", None,
                      tmp_path / "out", workers=0, progress=False)
    expected = {"scan_id": "doubled", "path": "doubled/doubled.ply",
                "warning": "warning: cleaning removed 40 of 1320 faces (3.0%: 0 degenerate, 40 duplicate)"}
    assert summary.ok and summary.examples == 2 and summary.warnings == [expected]
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["warnings"] == [expected]
    assert verify_dataset(tmp_path / "out").ok
