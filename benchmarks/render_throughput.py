"""Examples per second (and per core) of `dataprep render` for a job, by worker count.

    .venv/bin/python benchmarks/render_throughput.py                       # default.toml, 4 synthetic scans
    .venv/bin/python benchmarks/render_throughput.py --job render_jobs/paper_512.toml --scans 2 --views 4
    .venv/bin/python benchmarks/render_throughput.py --job render_jobs/paper_512.toml --scans 2 --views 4 --workers 1 --compare-raw

Renders N procedural scans (dataprep.synth.procedural, seeds 0..N-1) one scan per shard so that every worker
count has work to share, and prints the wall time, examples/s, examples/s per core and the
seconds per stage summed over workers. Each run is a whole `run_job`: worker processes started, the
plan made, every shard rendered and written, so start-up is included. With --compare-raw the same
job is also rendered as first measured (64 spp, no band, no denoiser), run by run beside it, and
the ratio of examples per core-hour is the target's (>= 2.5x; issue 27).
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
    parser.add_argument("--compare-raw", action="store_true",
                        help="also render the job at 64 spp without band or denoiser, and print the ratio")
    parser.add_argument("--json", type=Path)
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
        raw = dataclasses.replace(job, render=dataclasses.replace(
            job.render, spp=64, denoise="none", denoise_quality="high", keep_noisy=False, band_width=0, band_spp=0,
            band_denoised=False))
        variants = {"job": job, "raw 64 spp": raw} if args.compare_raw else {"job": job}
        rows = []
        for workers in args.workers:
            for name, spec in variants.items():
                out = tmp / f"out{workers}_{len(rows)}"
                summary = run_job(spec, tmp / "scans", tmp / "hdri", out, workers=workers, progress=False)
                rate = summary.examples / summary.wall_seconds
                rows.append({"variant": name, "workers": workers, "examples": summary.examples,
                             "wall_s": round(summary.wall_seconds, 2), "examples_per_s": round(rate, 3),
                             "examples_per_s_per_core": round(rate / cores, 3),
                             "examples_per_core_hour": round(3600 * rate / cores, 1),
                             "stage_s": {k: round(v, 2) for k, v in summary.seconds.items()}})
    report = {"job": str(args.job), "resolution": job.image.resolution, "spp": job.render.spp,
              "views_per_scan": job.camera.views_per_scan, "cores": cores, "runs": rows}
    print(json.dumps(report, indent=1))
    if args.compare_raw:
        for workers in args.workers:
            mine, first = (next(r for r in rows if r["variant"] == v and r["workers"] == workers) for v in variants)
            gain = mine["examples_per_s_per_core"] / first["examples_per_s_per_core"]
            report.setdefault("gain", {})[workers] = gain
            print(f"{workers} worker(s): {first['examples_per_core_hour']:.0f} -> {mine['examples_per_core_hour']:.0f} examples per "
                  f"core-hour, process start-up included ({gain:.2f}x; target >= 2.5x: {'met' if gain >= 2.5 else 'NOT met'}); "
                  f"{mine['examples_per_s_per_core']:.3f} examples/s per core against the first measured 0.20 on another "
                  f"machine ({mine['examples_per_s_per_core'] / 0.20:.2f}x)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
