"""Time each pass of one view: scene load, front maps, back maps, shaded RGB, EXR write.

    .venv/bin/python benchmarks/view_passes.py                         # CesiumMan, 512x512, 64 spp
    .venv/bin/python benchmarks/view_passes.py --scan SCAN --hdri HDRI --resolution 256 --spp 16

The first view pays kernel compilation; later views reuse the kernels (camera moved through
mi.traverse), so the script reports the first view and the median of the others separately.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from dataprep.render.example import Lighting, render_example
from dataprep.format.exr import encode_example
from dataprep.inputs.hdri import load_environment
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.render.timing import Timings
from dataprep.variant import mitsuba
from dataprep.inputs.prepare import prepare_scan
from dataprep.render.views import ViewSettings, camera_for

ASSETS = Path(__file__).resolve().parents[2] / "shared" / "assets"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scan", type=Path, default=ASSETS / "scans" / "CesiumMan" / "CesiumMan.glb")
    parser.add_argument("--hdri", type=Path, default=ASSETS / "hdri" / "studio_small_03_1k.hdr")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--views", type=int, default=6)
    args = parser.parse_args()

    mi = mitsuba()
    start = time.perf_counter()
    scan = prepare_scan(args.scan)
    environment = load_environment(args.hdri)
    load_seconds = time.perf_counter() - start
    settings = ViewSettings(resolution=args.resolution, spp=args.spp)
    _, radius = bounding_sphere(scan.vertices)
    start = time.perf_counter()
    rs = build_scene(scan, camera_for(radius, 0.0, settings), environment)
    scene_seconds = time.perf_counter() - start

    per_view = []
    for k in range(args.views):
        timings = Timings()
        camera = camera_for(radius, 360.0 * k / args.views, settings)
        layers, _ = render_example(rs, scan, environment, camera, Lighting(), spp=args.spp, seed=k,
                                   example_id=f"bench_v{k:03d}", timings=timings)
        timings.measure("exr_write", encode_example, layers)
        per_view.append(timings.seconds)
    passes = list(per_view[0])
    report = {
        "scan": str(args.scan), "hdri": str(args.hdri), "faces": int(len(scan.faces)),
        "resolution": args.resolution, "spp": args.spp, "variant": mi.variant(),
        "load_and_clean_s": round(load_seconds, 3), "scene_build_s": round(scene_seconds, 3),
        "first_view_s": {p: round(per_view[0][p], 4) for p in passes},
        "median_later_views_s": {p: round(statistics.median(v[p] for v in per_view[1:]), 4) for p in passes},
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
