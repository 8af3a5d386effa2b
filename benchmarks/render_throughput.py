"""Examples per second (and per core) of `dataprep render` for a job, by worker count.

    .venv/bin/python benchmarks/render_throughput.py                       # default.toml, 4 synthetic scans
    .venv/bin/python benchmarks/render_throughput.py --job render_jobs/paper_512.toml --scans 2 --views 4

Renders N procedural scans (dataprep.synth.procedural, seeds 0..N-1) one scan per shard so that every worker
count has work to share, and prints the wall time, examples/s, examples/s per core and the
seconds per stage summed over workers.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
from pathlib import Path

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.synth.procedural import write_synth_hdri, write_synth_person


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--job", type=Path, default=Path(__file__).resolve().parents[1] / "render_jobs" / "default.toml")
    parser.add_argument("--scans", type=int, default=4)
    parser.add_argument("--views", type=int, default=0, help="override views_per_scan (0: the job's)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    job = load_job(args.job)
    if args.views:
        job = dataclasses.replace(job, camera=dataclasses.replace(job.camera, views_per_scan=args.views))
    job = dataclasses.replace(job, output=dataclasses.replace(job.output, examples_per_shard=job.camera.views_per_scan))
    cores = os.cpu_count()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for k in range(args.scans):
            write_synth_person(tmp / "scans" / f"person{k}", seed=k)
        write_synth_hdri(tmp / "hdri" / "sky.exr", width=256)
        rows = []
        for workers in args.workers:
            summary = run_job(job, tmp / "scans", tmp / "hdri", tmp / f"out{workers}", workers=workers, progress=False)
            rate = summary.examples / summary.wall_seconds
            rows.append({"workers": workers, "examples": summary.examples, "wall_s": round(summary.wall_seconds, 2),
                         "examples_per_s": round(rate, 3), "examples_per_s_per_core": round(rate / cores, 3),
                         "stage_s": {k: round(v, 2) for k, v in summary.seconds.items()}})
    print(json.dumps({"job": str(args.job), "resolution": job.image.resolution, "spp": job.render.spp,
                      "views_per_scan": job.camera.views_per_scan, "cores": cores, "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
