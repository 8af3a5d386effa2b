"""Seconds per training step and examples per second of `model train`, by torch thread count.

    .venv/bin/python benchmarks/training.py                          # tiny config, CPU, 1 and 2 threads, 40 steps
    .venv/bin/python benchmarks/training.py --config paper --device cuda --steps 30 --resolution 512   # on a GPU
    .venv/bin/python benchmarks/training.py --keep out/bench/train   # keep the dataset and checkpoint (sampling.py uses it)

Renders render_jobs/train_tiny.toml on the synthetic person (at --resolution, which must be the
config's network.resolution), then runs model.train.train for --steps steps per setting and
times steps 5..N from the trainer's own clock (the first steps pay allocator warm-up and the
loader's start). One process; with two single-threaded runs side by side a 2-core machine does
~2.3x the work of one two-threaded run (docs/ambiguity.md), which the 1-thread row shows.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
from pathlib import Path

import torch

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.synth.procedural import write_synth_inputs
from model.config import load_config
from model.train import train

ROOT = Path(__file__).resolve().parents[1]
WARMUP = 5


def render_dataset(folder: Path, resolution: int) -> Path:
    scans, hdri = write_synth_inputs(folder / "inputs")
    job = load_job(ROOT / "render_jobs" / "train_tiny.toml")
    job = dataclasses.replace(job, image=dataclasses.replace(job.image, resolution=resolution))
    summary = run_job(job, scans, hdri, folder / "dataset", workers=1, progress=False)
    if not summary.ok:
        raise SystemExit(f"render failed: {summary.failures[:1] or summary.broken_shards[:1]}")
    return folder / "dataset"


def seconds_per_step(cfg, dataset: Path, out: Path, steps: int, device: str | None) -> dict:
    history = []
    result = train(cfg, str(dataset / "shard-*.tar"), out, max_steps=steps, progress=False, device=device,
          on_step=history.append)
    batch = cfg.train.batch_size
    elapsed = [r["step"] * batch / r["examples_per_s"] for r in history]  # the trainer's clock at each step
    per_step = (elapsed[-1] - elapsed[WARMUP - 1]) / (len(history) - WARMUP)
    return {"s_per_step": round(per_step, 4), "examples_per_s": round(batch / per_step, 2),
            "first_steps_s": round(elapsed[WARMUP - 1], 2), "checkpoint": result["checkpoint"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="tiny")
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    parser.add_argument("--keep", type=Path, help="keep the dataset and the last run here")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    cfg = load_config(args.config)
    if cfg.network.resolution != args.resolution:
        raise SystemExit(f"--resolution {args.resolution} differs from the {args.config} config's "
                         f"network.resolution {cfg.network.resolution}")
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, log_every=10 ** 9, num_workers=0))
    work = Path(tempfile.mkdtemp()) if args.keep is None else args.keep
    rows = {}
    try:
        dataset = render_dataset(work, args.resolution)
        for threads in args.threads:
            torch.set_num_threads(threads)
            run = work / f"run_{threads}threads"
            shutil.rmtree(run, ignore_errors=True)
            rows[threads] = seconds_per_step(cfg, dataset, run, args.steps, args.device)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    report = {"config": args.config, "resolution": args.resolution, "batch_size": cfg.train.batch_size,
              "device": device if device != "cuda" else torch.cuda.get_device_name(0),
              "steps_timed": args.steps - WARMUP, "by_torch_threads": rows}
    print(json.dumps(report, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
