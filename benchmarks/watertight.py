"""Rays through mesh edges: the geometry maps' errors with and without the watertight pass, and its cost.

    .venv/bin/python benchmarks/watertight.py                 # ~2 min on 2 cores
    .venv/bin/python benchmarks/watertight.py --views 4 --json out/bench/watertight.json

Errors (dataprep.synth.adversarial's meshes, every pixel against closed form): the pixel-centre rays
alone (``observe._trace``, what the maps were before the watertight pass) and
``observe.trace_watertight``. Counted per view: masked pixels whose back ray missed, front hits
that are not the nearest surface (more than 2e-3 r from the analytic near hit), back hits that
are not the farthest, and pixels whose line crosses the solid well inside its silhouette but
that are not masked.

Cost (paper_512.toml's cameras, 512x512, CesiumMan and the synthetic person): milliseconds of
the pixel-centre pass with its maps (``_trace`` + ``maps_from``, the whole pass before) and of what the watertight pass adds to it (detection and re-trace, timed
on their own) per view (medians over the views), the fraction of pixels traced again, and both as shares of the RGB pass
at 64 spp on the same views;
the target is geometry maps + mask <= 3% of RGB (docs/performance.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from dataprep.synth.adversarial import grid_box, uv_sphere
from dataprep.render.cameras import look_at, orthographic, perspective
from dataprep.inputs.hdri import discover_hdris, hdri_id, load_environment
from dataprep.jobs.spec import load_job
from dataprep.render.observe import DEPTH, _retrace, _trace, maps_from, suspicious_pixels, trace_watertight
from dataprep.jobs.plan import make_plan
from dataprep.inputs.scan import Scan
from dataprep.inputs.scans import discover_scans
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.render.shade import shade
from dataprep.synth.procedural import write_synth_person
from dataprep.jobs.worker import _camera, _prepare

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
SPHERE_R = 0.3
BOX = (np.array([-0.5, -0.5, -0.25]), np.array([0.5, 0.5, 0.25]))


def _scan(mesh, name: str) -> Scan:
    colours = np.full((len(mesh.vertices), 3), 0.5, np.float32)
    return Scan(name, Path(f"{name}.ply"), np.asarray(mesh.vertices, np.float64),
                np.asarray(mesh.faces, np.int64), vertex_colors=colours)


def sphere_lines(origins, directions):
    """Near and far ray parameters of the analytic sphere, and the line's distance from its centre."""
    b = (origins * directions).sum(1)
    closest = np.linalg.norm(origins - b[:, None] * directions, axis=1)
    half = np.sqrt(np.maximum(SPHERE_R ** 2 - closest ** 2, 0.0))
    return -b - half, -b + half, closest


def box_lines(origins, directions):
    """Near and far ray parameters of the analytic box (slabs), and whether the line enters it."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (BOX[0] - origins) / directions, (BOX[1] - origins) / directions
    near, far = np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)
    return near, far, near < far


def error_counts(camera, valid, values, near, far, inside, tolerance) -> dict:
    """Per-pixel errors of (valid, values) as returned by the tracers, against the closed form."""
    n = camera.height * camera.width
    origins, directions = camera.pixel_rays()
    z = lambda t: camera.world_to_camera(origins + directions * np.nan_to_num(t)[:, None])[:, 2]  # noqa: E731
    front, back = valid[:n], valid[n:]
    return {"unmasked_inside": int((inside & ~front).sum()),
            "back_missing": int((front & ~back).sum()),
            "front_not_nearest": int((inside & front & (np.abs(values[DEPTH, :n] - z(near)) > tolerance)).sum()),
            "back_not_farthest": int((inside & front & back & (np.abs(values[DEPTH, n:] - z(far)) > tolerance)).sum())}


def adversarial_views():
    """(name, scan, camera, closed form) for the two meshes whose edges pixel rays pass through."""
    sphere, box = _scan(uv_sphere(SPHERE_R), "uv_sphere"), _scan(grid_box(), "grid_box")
    for eye in ((0, 0, 3.0), (0, 0, -3.0)):           # along the sphere's poles
        for model in ("perspective", "orthographic"):
            camera = (perspective(192, 192, 20.0, look_at(eye, (0, 0, 0))) if model == "perspective"
                      else orthographic(192, 192, 0.8, look_at(eye, (0, 0, 0))))
            yield f"uv_sphere {model} {eye}", sphere, camera, "sphere"
    for size in (40, 80, 160):                        # head-on: every pixel ray through the box's grid
        for eye in ((0, 0, 3.0), (0, 3.0, 0)):
            up = (0, 0, 1) if eye[1] else (0, 1, 0)
            yield f"grid_box perspective {size}px {eye}", box, perspective(size, size, 30.0, look_at(eye, (0, 0, 0), up)), "box"
            yield (f"grid_box orthographic {size}px {eye}", box,
                   orthographic(size, size, size / 64.0, look_at(eye, (0, 0, 0), up)), "box")


def errors() -> list[dict]:
    rows = []
    for name, scan, camera, shape in adversarial_views():
        scene = build_scene(scan, camera)
        origins, directions = camera.pixel_rays()
        if shape == "sphere":
            near, far, closest = sphere_lines(origins, directions)
            inside, tolerance = closest < SPHERE_R * 0.999, 2e-3 * SPHERE_R
        else:
            near, far, inside = box_lines(origins, directions)
            tolerance = 2e-3 * 0.5
        before = _trace(scene, camera)
        valid, values, retraced = trace_watertight(scene, camera)
        rows.append({"view": name, "pixels_inside": int(inside.sum()), "retraced": retraced,
                     "before": error_counts(camera, before[0], before[1], near, far, inside, tolerance),
                     "after": error_counts(camera, valid, values, near, far, inside, tolerance)})
    return rows


def cost(job, folder: Path, hdri_folder: Path, views: int) -> dict:
    """Per view of ``job`` on one scan: pixel-centre pass, watertight pass and RGB at 64 spp (ms)."""
    job = dataclasses.replace(job, camera=dataclasses.replace(job.camera, views_per_scan=views))
    plan = make_plan(job, discover_scans(folder.parent), discover_hdris(hdri_folder))
    source = next(s for s in plan.scans if s.folder == folder)
    tasks = [t for shard in plan.shards for t in shard.examples if t.scan_id == source.scan_id]
    hdris = {hdri_id(p): p for p in plan.hdris}
    scan = _prepare(job, source)
    centre, radius = bounding_sphere(scan.vertices)
    plain, watertight, rgb, fraction, scene = [], [], [], [], None
    for k, task in enumerate([tasks[0], *tasks]):      # the first view once, untimed: compilation
        environment = load_environment(hdris[task.hdri_id])
        camera = _camera(job, centre, radius, task)
        if scene is None:
            scene = build_scene(scan, camera, environment, max_depth=job.render.max_depth, sampler=job.render.sampler)
        scene.set_environment_map(environment)
        scene.set_environment(task.rotation_deg, environment.scale_for(task.ev))
        scene.set_camera(camera)
        moments = [time.perf_counter()]
        shade(scene, camera, 64, task.seed & 0xFFFFFFFF)
        moments.append(time.perf_counter())
        valid, values, from_behind = _trace(scene, camera)
        moments.append(time.perf_counter())
        # What trace_watertight adds to the pixel-centre pass and the maps, timed on its own.
        pixels = np.flatnonzero(suspicious_pixels(camera, valid, values, from_behind))
        if len(pixels):
            _retrace(scene, camera, valid, values, pixels)
        moments.append(time.perf_counter())
        maps_from(camera, valid, values)
        moments.append(time.perf_counter())
        if k > 0:
            rgb.append(moments[1] - moments[0])
            plain.append(moments[2] - moments[1] + moments[4] - moments[3])
            watertight.append(moments[3] - moments[2])
            fraction.append(len(pixels) / (camera.width * camera.height))
    ms = lambda xs: 1000 * statistics.median(xs)  # noqa: E731 - median: a kernel compile is not a cost per view
    return {"views": len(rgb), "faces": len(scan.faces), "resolution": job.image.resolution,
            "rgb_64spp_ms": ms(rgb), "pixel_centre_ms": ms(plain), "watertight_extra_ms": ms(watertight),
            "retraced_fraction": statistics.mean(fraction), "max_retraced_fraction": max(fraction)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=8, help="views per scan for the cost")
    parser.add_argument("--hdri", type=Path, default=ASSETS / "hdri")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    rows = errors()
    kinds = list(rows[0]["before"])
    print("| view | pixels inside | traced again | " + " | ".join(f"{k} before / after" for k in kinds) + " |")
    print("|---" * (3 + len(kinds)) + "|")
    for r in rows:
        print(f"| {r['view']} | {r['pixels_inside']} | {r['retraced']} | "
              + " | ".join(f"{r['before'][k]} / {r['after'][k]}" for k in kinds) + " |")
    totals = {side: {k: sum(r[side][k] for r in rows) for k in kinds} for side in ("before", "after")}
    print(f"\nall views: before {totals['before']}, after {totals['after']}\n")

    job = load_job(ROOT / "render_jobs" / "paper_512.toml")
    costs = {}
    with tempfile.TemporaryDirectory() as tmp:
        folders = {"CesiumMan": ASSETS / "scans" / "CesiumMan",
                   "synthetic": write_synth_person(Path(tmp) / "synth_person", seed=0).parent}
        for name, folder in folders.items():
            costs[name] = c = cost(job, folder, args.hdri, args.views)
            extra, total = c["watertight_extra_ms"], c["pixel_centre_ms"] + c["watertight_extra_ms"]
            print(f"{name} ({c['faces']:,} faces, {c['resolution']}px, {c['views']} views): pixel-centre pass "
                  f"{c['pixel_centre_ms']:.1f} ms, watertight pass +{extra:.1f} ms (detection + re-trace of "
                  f"{100 * c['retraced_fraction']:.2f}% of the pixels, at most {100 * c['max_retraced_fraction']:.2f}%); "
                  f"RGB at 64 spp {c['rgb_64spp_ms']:.0f} ms; geometry maps = {100 * total / c['rgb_64spp_ms']:.2f}% "
                  f"of RGB (target <= 3%: {'met' if total <= 0.03 * c['rgb_64spp_ms'] else 'NOT met'}), "
                  f"the watertight part {100 * extra / c['rgb_64spp_ms']:.2f}%")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"errors": rows, "totals": totals, "cost": costs}, indent=1))


if __name__ == "__main__":
    main()
