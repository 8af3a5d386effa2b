"""Examples per second that the model's data loader decodes from 512x512 shards.

    .venv/bin/python benchmarks/loader.py                        # 2 workers, paper config's loader settings
    .venv/bin/python benchmarks/loader.py --workers 0 1 2 --examples 400 --json out/bench/loader.json

Renders a small 512x512 dataset once (paper_512.toml's cameras and point counts, 2 scans x 8
views, 1 spp: the sample count does not change what decoding costs), then reads it through
model.data.make_loader with the paper config (batch 4, 8,192 + 8,192 points per example,
shuffle buffer 2,000) and --workers DataLoader workers, cycling the shards (`resample`) until
--examples examples have come out; the first batch (worker start-up) is not timed. Also the cost
per example of each decoding step in one process (tar read, EXR decode, npz + JSON decode,
model tensors). Target: >= 100 examples/s on 2 workers.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

from dataprep.format.exr import decode_example
from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.format.shards import decode_members, decode_npz, iter_members
from dataprep.synth.procedural import write_synth_hdri, write_synth_person
from model.config import paper
from model.data import example_tensors, make_loader

ROOT = Path(__file__).resolve().parents[1]
TARGET = 100.0


def render_dataset(out: Path) -> list[Path]:
    job = load_job(ROOT / "render_jobs" / "paper_512.toml")
    job = dataclasses.replace(job, render=dataclasses.replace(job.render, spp=1),
                              camera=dataclasses.replace(job.camera, views_per_scan=8),
                              output=dataclasses.replace(job.output, examples_per_shard=8))
    for k in range(2):
        write_synth_person(out / "scans" / f"person{k}", seed=k)
    write_synth_hdri(out / "hdri" / "sky.exr", width=256)
    summary = run_job(job, out / "scans", out / "hdri", out / "dataset", workers=1, progress=False)
    assert summary.ok, summary.failures
    return sorted((out / "dataset").glob("shard-*.tar"))


def loader_rate(shards: list[Path], workers: int, examples: int) -> float:
    cfg = paper()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_workers=workers))
    loader = make_loader([str(s) for s in shards], cfg, resample=True)
    seen, start = 0, None
    while seen < examples:
        for batch in loader:
            if start is None:
                start = time.perf_counter()  # after the first batch: workers are up
                continue
            seen += len(batch["key"])
            if seen >= examples:
                break
        loader.dataset.set_epoch(loader.dataset.epoch + 1)
    return seen / (time.perf_counter() - start)


def decode_steps(shards: list[Path]) -> dict:
    """Median milliseconds per example of each decoding step, in this process."""
    cfg = paper()
    steps = {"tar read": [], "exr decode": [], "npz + json decode": [], "model tensors": []}
    for shard in shards:
        members_iter = iter_members(shard)
        while True:
            start = time.perf_counter()
            item = next(members_iter, None)
            if item is None:
                break
            steps["tar read"].append(time.perf_counter() - start)
            key, members = item
            start = time.perf_counter()
            decode_example(members["exr"], planar=True)  # as the dataset decodes
            steps["exr decode"].append(time.perf_counter() - start)
            start = time.perf_counter()
            decode_npz(members["npz"]), json.loads(members["json"])
            steps["npz + json decode"].append(time.perf_counter() - start)
            example = decode_members(shard, key, members, planar=True)
            start = time.perf_counter()
            example_tensors(example, resolution=cfg.network.resolution, depth_scale_m=cfg.observations.depth_scale_m,
                            surface_points=cfg.loss.surface_points,
                            near_points=cfg.loss.near_points)
            steps["model tensors"].append(time.perf_counter() - start)
    return {name: round(1000 * statistics.median(v), 2) for name, v in steps.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[2])
    parser.add_argument("--examples", type=int, default=400)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        shards = render_dataset(Path(tmp))
        steps = decode_steps(shards)
        rates = {workers: loader_rate(shards, workers, args.examples) for workers in args.workers}
    print(json.dumps({"ms_per_example": steps, "examples_per_s": {w: round(r, 1) for w, r in rates.items()}}, indent=1))
    for workers, rate in rates.items():
        if workers == 2:
            print(f"loader, 512x512, 2 workers: {rate:.0f} examples/s (target >= {TARGET:.0f}: "
                  f"{'met' if rate >= TARGET else 'NOT met'})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"ms_per_example": steps, "examples_per_s": rates}, indent=1))


if __name__ == "__main__":
    main()
