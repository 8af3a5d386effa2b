"""How the cost of one example grows with resolution, mesh size, image coverage and views per scan.

    .venv/bin/python benchmarks/render_scaling.py                 # every sweep (~6 min on 2 cores)
    .venv/bin/python benchmarks/render_scaling.py --sweeps faces coverage --json out/bench/scaling.json

Resolution, faces and coverage: the passes of one view (shaded RGB at 64 spp, geometry maps,
point samples of paper_512.toml, EXR + npz encoding), medians over the views after the first
(the first compiles kernels), on the synthetic person under the studio HDRI. Faces: the person
midpoint-subdivided (UVs interpolated) and decimated by the pipeline's own `scans.max_faces` to
25k / 100k / 400k. Coverage: the same camera with a tighter framing margin, so the person fills
more of the image. Views per scan: `dataprep render`'s shard renderer on one scan (default.toml,
256x256), so the once-per-scan costs (load, clean, scene build, kernel compilation, point-search
trees) are amortised over 1 / 4 / 16 / 64 views.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from dataprep.render.cameras import framed_camera
from dataprep.inputs.clean import clean_scan
from dataprep.render.example import Lighting, render_example
from dataprep.inputs.hdri import load_environment
from dataprep.jobs.spec import load_job
from dataprep.inputs.normals import shading_normals
from dataprep.render.points import PointSampler
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.synth.procedural import write_synth_person
from dataprep.render.timing import Timings
from dataprep.inputs.prepare import prepare_scan
from dataprep.jobs.worker import _encode

from render_stages import ASSETS, ROOT, stage_breakdown  # this folder is on sys.path when run as a script

PAPER = load_job(ROOT / "render_jobs" / "paper_512.toml")


def view_passes(scan, environment, *, resolution=512, spp=64, margin=1.05, views=4) -> dict:
    """Median seconds of each pass over views 1..views-1 (view 0 compiles), and the mask coverage."""
    _, radius = bounding_sphere(scan.vertices)
    camera = lambda k: framed_camera("perspective", resolution, (0, 0, 0), radius, yaw_deg=360.0 * k / views + 15.0,  # noqa: E731
                                     fov_deg=30.0, margin=margin)
    normals = shading_normals(scan.vertices, scan.faces)
    scene = build_scene(scan, camera(0), environment, normals=normals)
    sampler = PointSampler(scan, normals)
    rows, coverage = [], []
    for k in range(views):
        timings = Timings()
        layers, meta = render_example(scene, scan, environment, camera(k), Lighting(), spp=spp, seed=k,
                                      example_id=f"bench_v{k:03d}", timings=timings)
        points = timings.measure("points", sampler.sample, camera(k), PAPER.points, k)
        timings.measure("encode", _encode, layers, meta, points, "zip")
        rows.append(timings.seconds)
        coverage.append(float(layers["mask"].mean()))
    passes = {"rgb": "shaded_rgb", "geometry": "geometry_maps", "points": "points", "encode": "encode"}
    out = {name: statistics.median(r[key] for r in rows[1:]) for name, key in passes.items()}
    out["coverage"] = statistics.median(coverage)
    return out


def subdivided(scan, times: int):
    """Midpoint subdivision with UVs interpolated (seams are split vertices, so this is exact)."""
    vertices, faces, uv = scan.vertices, scan.faces, scan.uv
    for _ in range(times):
        vertices, faces, attributes = trimesh.remesh.subdivide(vertices, faces, vertex_attributes={"uv": uv})
        uv = attributes["uv"]
    return scan.with_geometry(np.asarray(vertices), np.asarray(faces), uv=np.asarray(uv))


def sweep_resolution(scan, environment):
    return [{"resolution": r, **view_passes(scan, environment, resolution=r)} for r in (256, 512, 1024)]


def sweep_faces(scan, environment):
    fine = subdivided(scan, 2)  # 31k -> 496k faces
    rows = []
    for target in (25_000, 100_000, 400_000):
        mesh = clean_scan(fine, max_faces=target)
        rows.append({"faces": int(len(mesh.faces)), **view_passes(mesh, environment)})
    return rows


def sweep_coverage(scan, environment):
    return [{"margin": m, **view_passes(scan, environment, margin=m)} for m in (1.05, 0.75, 0.55)]


def sweep_views(scan_folder: Path, hdri_folder: Path):
    job = load_job(ROOT / "render_jobs" / "default.toml")
    rows = []
    for views in (1, 4, 16, 64):
        row = stage_breakdown(job, scan_folder, hdri_folder, views)
        s = row["per_example_s"]
        rows.append({"views_per_scan": views, "load": s["load"], "rgb": s["rgb"], "wall": s["wall"],
                     "examples_per_s": 1.0 / s["wall"]})
    return rows


def table(rows: list[dict]) -> str:
    keys = list(rows[0])
    fmt = lambda k, v: f"{v:.3f}" if isinstance(v, float) and k != "coverage" else (  # noqa: E731
        f"{100 * v:.1f}%" if k == "coverage" else f"{v:,}")
    lines = ["| " + " | ".join(keys) + " |", "|---" * len(keys) + "|"]
    lines += ["| " + " | ".join(fmt(k, r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", nargs="+", default=["resolution", "faces", "coverage", "views"],
                        choices=["resolution", "faces", "coverage", "views"])
    parser.add_argument("--hdri", type=Path, default=ASSETS / "hdri" / "studio_small_03_1k.hdr")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    report = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_synth_person(Path(tmp) / "synth_person", seed=0).parent
        hdri_folder = Path(tmp) / "hdri"
        hdri_folder.mkdir()
        (hdri_folder / args.hdri.name).symlink_to(args.hdri)
        scan = prepare_scan(folder / "synth_person.obj")
        environment = load_environment(args.hdri)
        for name in args.sweeps:
            start = time.perf_counter()
            rows = sweep_views(folder, hdri_folder) if name == "views" else globals()[f"sweep_{name}"](scan, environment)
            report[name] = rows
            print(f"\n## {name} ({time.perf_counter() - start:.0f} s; seconds per example)\n\n{table(rows)}", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
