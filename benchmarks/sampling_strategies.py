"""Seconds per sample for each denoising strategy (the paper's Table 1 runtime column), and the
ratio every-step / final-only.

    .venv/bin/python benchmarks/sampling_strategies.py --checkpoint out/demo/run/checkpoint.pt \
        --shards out/demo/dataset --key synth_person_v000 --steps 100
    # after benchmarks/training.py --keep out/bench/train (what benchmarks/run_all.sh does):
    .venv/bin/python benchmarks/sampling_strategies.py --checkpoint out/bench/train/run_2threads/checkpoint.pt \
        --shards out/bench/train/dataset --key synth_person_v000

Strategies: render every step, every 10, every 25, final only (generate everywhere, surface
reconstructed once at the end). Render steps sphere-trace every foreground pixel.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from model.sample import from_shard_example, load_model, sample

TARGET = 55  # the paper's Table 1: 496 s vs 9 s per sample


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--shards", required=True)
    parser.add_argument("--key", required=True)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--mesh-resolution", type=int, default=128)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--strategies", type=int, nargs="+", default=[1, 10, 25, 0],
                        help="render every K steps; 0 = final only")
    args = parser.parse_args()
    model, cfg = load_model(args.checkpoint)
    cond = from_shard_example(args.shards, args.key, cfg)
    rows = {}
    for every in args.strategies:
        result = sample(model, cfg, cond, num_samples=1, steps=args.steps, render_every=every,
                        mesh_resolution=args.mesh_resolution)
        name = "final only" if every == 0 else f"render every {every}"
        rows[name] = {"s_per_sample": round(result["seconds"]["per_sample"], 3),
                      "render_steps": sum(s["render"] for s in result["steps"])}
    report = {"steps": args.steps, "resolution": cfg.network.resolution, "strategies": rows}
    if "final only" in rows and "render every 1" in rows:
        report["every_step_over_final_only"] = round(rows["render every 1"]["s_per_sample"] /
                                                     rows["final only"]["s_per_sample"], 1)
    print(json.dumps(report, indent=1))
    if "every_step_over_final_only" in report:
        ratio = report["every_step_over_final_only"]
        print(f"final only vs render every step ({args.steps} steps, {cfg.network.resolution}x{cfg.network.resolution}, "
              f"mesh {args.mesh_resolution}^3): {ratio}x faster (target >= {TARGET}x: {'met' if ratio >= TARGET else 'NOT met'})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
