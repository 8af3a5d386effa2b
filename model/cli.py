"""`model` command line. Thin: parses arguments and calls library functions.

    model inspect EXAMPLE.exr
    model train --shards out/ds --config tiny --out runs/tiny [--resume] [--max-steps N]
    model sample --checkpoint runs/tiny/checkpoint.pt --image person.png --num-samples 4 --out samples/
    torchrun --nproc_per_node 2 -m model.cli train --shards out/ds --config tiny --out runs/ddp
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dataprep.format.exr import ExrError, read_example
from dataprep.format.schema import LAYERS_BY_NAME, OBSERVATION_CHANNELS, OBSERVATION_LAYERS, observation_set
from model.config import DEFAULT_MESH_RESOLUTION


def inspect(path: Path) -> str:
    """A per-layer summary of one example EXR, read the way the model reads it."""
    layers = read_example(path)
    mask = layers["mask"][..., 0] > 0 if "mask" in layers else None
    lines = [f"{path}: {next(iter(layers.values())).shape[1]}x{next(iter(layers.values())).shape[0]}, "
             f"{int(mask.sum()) if mask is not None else '?'} foreground pixels"]
    for name, array in layers.items():
        values = array[mask] if mask is not None and name not in ("rgb", "mask") else array.reshape(-1, array.shape[-1])
        lo, hi = (values.min(0), values.max(0)) if len(values) else (np.zeros(1), np.zeros(1))
        lines.append(f"  {name:<13} {LAYERS_BY_NAME[name].pixel_type:<5} "
                     f"min {np.round(lo.astype(np.float64), 4).tolist()} "
                     f"max {np.round(hi.astype(np.float64), 4).tolist()}")
    if all(layer.name in layers for layer in OBSERVATION_LAYERS):
        lines.append(f"  observation set x0: {observation_set(layers).shape} ({OBSERVATION_CHANNELS} channels)")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """Every `model` subcommand and its options (docs/cli.md is checked against it)."""
    parser = argparse.ArgumentParser(prog="model", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    p = commands.add_parser("inspect", help="summarise example EXRs as the model's reader sees them")
    p.add_argument("exr", type=Path, nargs="+")
    p = commands.add_parser("train", help="train DiffHuman on rendered shards")
    p.add_argument("--shards", required=True, help="dataset folder, glob or brace pattern of shard .tar files")
    p.add_argument("--config", default="tiny", help="'tiny', 'paper', 'paper_cfg' or a TOML file (preset + overrides)")
    p.add_argument("--out", type=Path, required=True, help="run folder: checkpoint.pt, metrics.jsonl, config.json")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (default: config)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda when available)")
    p.add_argument("--skip-corrupt", action="store_true",
                   help="skip and count corrupt examples instead of stopping at the first one")
    p.add_argument("--no-progress", action="store_true")
    p = commands.add_parser("sample", help="sample several 3D humans for one image")
    p.add_argument("--checkpoint", type=Path, required=True)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--image", type=Path, help="RGBA PNG (alpha = person) or RGB image with --mask")
    source.add_argument("--key", help="an example key from --shards (uses its true camera)")
    p.add_argument("--mask", type=Path, default=None, help="mask image for an RGB --image (white = person)")
    p.add_argument("--shards", default=None, help="dataset for --key")
    p.add_argument("--num-samples", type=int, default=4)
    p.add_argument("--steps", type=int, default=100, help="DDIM steps")
    p.add_argument("--render-every", default="final",
                   help="'final' (generate everywhere, reconstruct at the end: the paper's default) or K (render every K steps)")
    p.add_argument("--guidance", type=float, default=1.0, help="classifier-free guidance weight w (1 = none; docs/model.md)")
    p.add_argument("--eta", type=float, default=0.0, help="DDIM eta (0 = deterministic given the seed)")
    p.add_argument("--seed", type=int, default=0, help="sample i uses seed + i")
    p.add_argument("--mesh-resolution", type=int, default=DEFAULT_MESH_RESOLUTION,
                   help="marching-cubes grid of the final mesh (default %(default)s; 512 as the paper)")
    p.add_argument("--out", type=Path, required=True)

    p = commands.add_parser("eval", help="the paper's metrics on test shards, best-of-N and mean ± std")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--shards", required=True)
    p.add_argument("--num-samples", type=int, default=5)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--max-examples", type=int, default=None)
    p.add_argument("--mesh-resolution", type=int, default=DEFAULT_MESH_RESOLUTION,
                   help="marching-cubes grid of the scored meshes (default %(default)s; 512 as the paper)")
    p.add_argument("--strategies", action="store_true",
                   help="also time render every 1, 10, 25 steps and final only (the paper's Table 1)")
    p.add_argument("--out", type=Path, required=True, help="metrics.json, metrics.md and per-example samples")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "eval":
            from .evaluate import evaluate, markdown_table, strategy_timings, write_report
            from .sample import load_model
            model, cfg = load_model(args.checkpoint)
            report = evaluate(model, cfg, args.shards, num_samples=args.num_samples, steps=args.steps,
                              max_examples=args.max_examples, mesh_resolution=args.mesh_resolution, out=args.out)
            if args.strategies:
                report["strategies"] = strategy_timings(model, cfg, args.shards, args.steps, args.mesh_resolution)
            write_report(report, args.out)
            print(markdown_table(report))
        elif args.command == "sample":
            from .sample import from_photo, from_shard_example, load_model, sample, write_outputs
            model, cfg = load_model(args.checkpoint)
            resolution = cfg.network.resolution
            if args.key is not None:
                if args.shards is None:
                    raise ValueError("--key needs --shards")
                cond = from_shard_example(args.shards, args.key, cfg)
            else:
                cond = from_photo(args.image, args.mask, resolution)
            render_every = 0 if args.render_every == "final" else int(args.render_every)
            result = sample(model, cfg, cond, num_samples=args.num_samples, steps=args.steps, eta=args.eta,
                            render_every=render_every, guidance=args.guidance, seed=args.seed,
                            mesh_resolution=args.mesh_resolution)
            summary = write_outputs(model, cond, result, args.out)
            print(json.dumps({k: summary[k] for k in ("key", "samples", "seconds", "meshes")}, indent=1))
        elif args.command == "inspect":
            for path in args.exr:
                print(inspect(path))
        elif args.command == "train":
            from .config import load_config
            from .train import NonFiniteLoss, train
            cfg = load_config(args.config)
            try:
                result = train(cfg, args.shards, args.out, resume=args.resume, max_steps=args.max_steps,
                               progress=not args.no_progress, device=args.device, skip_corrupt=args.skip_corrupt)
            except NonFiniteLoss as error:
                print(f"model: {error}", file=sys.stderr)
                return 3
            last = result["last"] or {}
            print(json.dumps({"step": result["step"], "checkpoint": result["checkpoint"],
                              "last": {k: round(v, 5) for k, v in last.items() if isinstance(v, float)}}, indent=1))
    except (ExrError, ValueError, FileNotFoundError) as error:
        print(f"model: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
