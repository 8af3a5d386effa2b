"""Per-example cost of each render stage, for real job settings, with the render targets.

    .venv/bin/python benchmarks/render_stages.py                      # default.toml + paper_512.toml, CesiumMan + synthetic
    .venv/bin/python benchmarks/render_stages.py --views 8            # quicker: 8 views per scan (load amortised over 8)
    .venv/bin/python benchmarks/render_stages.py --json out/bench/stages.json

Runs `dataprep render`'s own shard renderer (dataprep.jobs.worker.render_shard) in this process on
one scan, one shard, so the numbers are the pipeline's, not a re-implementation's. Per example:
scan load + clean + scene build amortised over the scan's views, shaded RGB, geometry maps (mask,
front and back albedo, normals and depth: one wavefront), point samples and encoding (EXR + npz +
JSON; both on the finishing thread, overlapped with rendering), the shard write, and the wall
time. The RGB and geometry passes are timed again over the same views, alone (nothing beside
them), as the references of the targets.
Targets (docs/performance.md):

- geometry maps + mask <= 3% of the RGB pass at 64 spp;
- everything except RGB path tracing <= 10% of the per-example time (paper_512.toml: 76 views, 512x512).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from dataprep.jobs.spec import load_job
from dataprep.jobs.plan import make_plan
from dataprep.inputs.scans import discover_scans
from dataprep.synth.procedural import write_synth_person
from dataprep.inputs.hdri import discover_hdris, hdri_id, load_environment
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.render.observe import observe
from dataprep.render.shade import shade
from dataprep.jobs.worker import _camera, _prepare, render_shard

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
PASSES = {"load": ("load",), "rgb": ("shaded_rgb",), "band": ("band",), "denoise": ("denoise",), "geometry": ("geometry_maps",),
          "points": ("points",), "encode": ("encode",), "write": ("write",)}


def passes_alone(job, source, tasks, hdris: dict) -> dict:
    """Mean seconds of the shaded RGB and of the geometry maps over every view of the shard, each
    pass alone (nothing beside it): the references of the targets. The first view is rendered once
    untimed before (kernel compilation)."""
    scan = _prepare(job, source)
    centre, radius = bounding_sphere(scan.vertices)
    rgb, geometry, scene = [], [], None
    for k, task in enumerate([tasks[0], *tasks]):
        environment = load_environment(hdris[task.hdri_id])
        camera = _camera(job, centre, radius, task)
        if scene is None:
            scene = build_scene(scan, camera, environment, max_depth=job.render.max_depth, sampler=job.render.sampler)
        scene.set_environment_map(environment)
        scene.set_environment(task.rotation_deg, environment.scale_for(task.ev))
        start = time.perf_counter()
        shade(scene, camera, job.render.spp, task.seed & 0xFFFFFFFF)
        middle = time.perf_counter()
        observe(scene, camera)
        if k > 0:
            rgb.append(middle - start)
            geometry.append(time.perf_counter() - middle)
    return {"rgb_alone": statistics.mean(rgb), "geometry_alone": statistics.mean(geometry)}


def stage_breakdown(job, scan_folder: Path, hdri_folder: Path, views: int) -> dict:
    """One scan rendered as one shard of ``job`` (views overridden when > 0) -> seconds per example."""
    if views:
        job = dataclasses.replace(job, camera=dataclasses.replace(job.camera, views_per_scan=views))
    job = dataclasses.replace(job, output=dataclasses.replace(job.output, examples_per_shard=job.camera.views_per_scan))
    with tempfile.TemporaryDirectory() as tmp:
        scans = Path(tmp) / "scans"
        shutil.copytree(scan_folder, scans / scan_folder.name)
        plan = make_plan(job, discover_scans(scans), discover_hdris(hdri_folder))
        (shard,) = plan.shards
        sources = {s.scan_id: s for s in plan.scans}
        hdris = {hdri_id(p): p for p in plan.hdris}
        start = time.perf_counter()
        record = render_shard(job, shard, sources, hdris, scans, hdri_folder, Path(tmp) / "out", plan.fingerprint())
        wall = time.perf_counter() - start
        source = next(iter(sources.values()))
        faces = len(_prepare(job, source).faces)
        alone = passes_alone(job, source, shard.examples, hdris)
    if record["failures"]:
        raise RuntimeError(f"{scan_folder}: {record['failures'][0]['reason']}")
    n = record["count"]
    per_example = {stage: sum(record["passes"].get(p, 0.0) for p in names) / n for stage, names in PASSES.items()}
    per_example["wall"] = wall / n
    per_example.update(alone)
    return {"examples": n, "faces": faces, "resolution": job.image.resolution, "spp": job.render.spp,
            "points": job.points.surface + job.points.near, "per_example_s": per_example}


def targets(row: dict) -> dict:
    s = row["per_example_s"]
    return {"geometry_over_rgb": s["geometry_alone"] / s["rgb_alone"],
            "non_rgb_fraction": 1.0 - s["rgb_alone"] / s["wall"]}


def markdown(rows: list[dict]) -> str:
    stages = list(PASSES) + ["wall", "rgb_alone", "geometry_alone"]
    lines = ["| job | scan | faces | views | " + " | ".join(stages) + " | geometry / RGB | non-RGB share |",
             "|---" * (len(stages) + 6) + "|"]
    for r in rows:
        s, t = r["per_example_s"], r["targets"]
        lines.append(f"| {r['job']} | {r['scan']} | {r['faces']:,} | {r['examples']} | "
                     + " | ".join(f"{s[k] * 1000:.0f}" for k in stages)
                     + f" | {100 * t['geometry_over_rgb']:.1f}% | {100 * t['non_rgb_fraction']:.1f}% |")
    return "\n".join(lines) + ("\n\n(milliseconds per example; points and encode run on the finishing thread, "
                               "overlapped with the next view's rendering; rgb and geometry are the passes during the run, "
                               "*_alone the same passes over the same views with nothing beside them; "
                               "geometry / RGB = geometry_alone / rgb_alone; non-RGB share = 1 - rgb_alone / wall)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=Path, nargs="+",
                        default=[ROOT / "render_jobs" / "default.toml", ROOT / "render_jobs" / "paper_512.toml"])
    parser.add_argument("--scans", nargs="+", default=["CesiumMan", "synthetic"],
                        help="'synthetic' (dataprep.synth.procedural, seed 0) or a folder name under ../shared/assets/scans")
    parser.add_argument("--hdri", type=Path, default=ASSETS / "hdri")
    parser.add_argument("--views", type=int, default=0, help="views per scan (0: the job's own)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folders = {}
        for name in args.scans:
            folders[name] = ASSETS / "scans" / name if name != "synthetic" else write_synth_person(
                Path(tmp) / "synth_person", seed=0).parent
        for job_path in args.jobs:
            job = load_job(job_path)
            for name, folder in folders.items():
                row = stage_breakdown(job, Path(folder), args.hdri, args.views)
                row.update(job=job_path.name, scan=name, targets=targets(row))
                rows.append(row)
                print(f"{job_path.name} {name}: {row['examples']} examples, "
                      f"{row['per_example_s']['wall']:.3f} s per example", flush=True)
    print(markdown(rows))
    print()
    for r in rows:
        t = r["targets"]
        print(f"{r['job']} {r['scan']}: geometry + mask = {100 * t['geometry_over_rgb']:.1f}% of RGB "
              f"(target <= 3%: {'met' if t['geometry_over_rgb'] <= 0.03 else 'NOT met'}); "
              f"non-RGB = {100 * t['non_rgb_fraction']:.1f}% of the example (target <= 10%"
              + (f" for paper_512: {'met' if t['non_rgb_fraction'] <= 0.10 else 'NOT met'})"
                 if r["job"] == "paper_512.toml" else ", stated for paper_512 only)"))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
