"""Resident memory of one render worker over a long job: does it stay flat across 100 scans?

    .venv/bin/python benchmarks/render_memory.py                 # 100 scans, 2 views each, 256x256, 16 spp (~2 min)
    .venv/bin/python benchmarks/render_memory.py --scans 300 --views 4 --spp 64 --json out/bench/memory.json

Renders the job in this process (`--workers 0`: the process is the one worker, never recycled,
so a leak cannot hide behind worker recycling), one scan per shard, so every scan builds and
drops its own Mitsuba scene, as a real job does. Scans are procedural people (dataprep.synth.procedural,
10 distinct seeds, each copied under 10 scan ids: every scan id is loaded, cleaned and rendered
from scratch). A thread samples VmRSS from /proc/self/status every 50 ms; the report gives the
peak RSS of each tenth of the job. Target: the last tenth's peak within +-10% of the second
tenth's (the first tenth includes the imports and the first kernel compilations).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import threading
import time
from pathlib import Path

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.synth.procedural import write_synth_hdri, write_synth_person

ROOT = Path(__file__).resolve().parents[1]


def rss_bytes() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status (Linux only)")


class RssSampler(threading.Thread):
    """(seconds since start, RSS bytes, shards finished) every ``period`` seconds."""

    def __init__(self, records: Path, period: float = 0.05):
        super().__init__(daemon=True)
        self.records, self.period, self.samples = records, period, []
        self.stopped = threading.Event()

    def run(self):
        start = time.perf_counter()
        while not self.stopped.is_set():
            done = len(list(self.records.glob("*.json"))) if self.records.is_dir() else 0
            self.samples.append((time.perf_counter() - start, rss_bytes(), done))
            self.stopped.wait(self.period)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=100)
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--spp", type=int, default=16)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    job = load_job(ROOT / "render_jobs" / "default.toml")
    job = dataclasses.replace(
        job, image=dataclasses.replace(job.image, resolution=args.resolution),
        render=dataclasses.replace(job.render, spp=args.spp),
        camera=dataclasses.replace(job.camera, views_per_scan=args.views),
        output=dataclasses.replace(job.output, examples_per_shard=args.views))  # one scan per shard
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        distinct = [write_synth_person(tmp / "distinct" / f"seed{k}", seed=k).parent for k in range(10)]
        for k in range(args.scans):
            shutil.copytree(distinct[k % 10], tmp / "scans" / f"person{k:04d}")
        write_synth_hdri(tmp / "hdri" / "sky.exr", width=256)
        sampler = RssSampler(tmp / "out" / "records")
        sampler.start()
        summary = run_job(job, tmp / "scans", tmp / "hdri", tmp / "out", workers=0, progress=False)
        sampler.stopped.set()
        sampler.join()
    if not summary.ok:
        raise SystemExit(f"render failed: {summary.failures[:1] or summary.broken_shards[:1]}")
    tenths = []
    for k in range(10):
        lo, hi = k * args.scans / 10, (k + 1) * args.scans / 10
        peak = max((rss for _, rss, done in sampler.samples if lo <= done < hi), default=0)
        tenths.append(peak)
    growth = tenths[-1] / tenths[1] - 1.0
    report = {"scans": args.scans, "views_per_scan": args.views, "resolution": args.resolution, "spp": args.spp,
              "examples": summary.examples, "wall_s": round(summary.wall_seconds, 1),
              "peak_rss_mib_per_tenth": [round(p / 2**20, 1) for p in tenths],
              "peak_rss_mib": round(max(rss for _, rss, _ in sampler.samples) / 2**20, 1),
              "last_over_second_tenth": round(growth, 4)}
    print(json.dumps(report, indent=1))
    print(f"memory over {args.scans} scans in one worker: last tenth's peak {tenths[-1] / 2**20:.0f} MiB vs second "
          f"tenth's {tenths[1] / 2**20:.0f} MiB = {100 * growth:+.1f}% (target within +-10%: "
          f"{'met' if abs(growth) <= 0.10 else 'NOT met'})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({**report, "samples": sampler.samples}, indent=1))


if __name__ == "__main__":
    main()
