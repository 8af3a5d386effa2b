"""`model` command line. Thin: parses arguments and calls library functions.

    model inspect EXAMPLE.exr
    model train --shards out/ds --config tiny --out runs/tiny [--resume] [--max-steps N]
    torchrun --nproc_per_node 2 -m model.cli train --shards out/ds --config tiny --out runs/ddp
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dataprep.exr import ExrError, read_example
from dataprep.schema import LAYERS_BY_NAME, OBSERVATION_CHANNELS, OBSERVATION_LAYERS, observation_set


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="model", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    p = commands.add_parser("inspect", help="summarise example EXRs as the model's reader sees them")
    p.add_argument("exr", type=Path, nargs="+")
    p = commands.add_parser("train", help="train DiffHuman on rendered shards")
    p.add_argument("--shards", required=True, help="dataset folder, glob or brace pattern of shard .tar files")
    p.add_argument("--config", default="tiny", help="'tiny', 'paper' or a TOML file (preset + overrides)")
    p.add_argument("--out", type=Path, required=True, help="run folder: checkpoint.pt, metrics.jsonl, config.json")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (default: config)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda when available)")
    p.add_argument("--skip-corrupt", action="store_true",
                   help="skip and count corrupt examples instead of stopping at the first one")
    p.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        if args.command == "inspect":
            for path in args.exr:
                print(inspect(path))
        elif args.command == "train":
            from .config import load_config
            from .train import train
            cfg = load_config(args.config)
            result = train(cfg, args.shards, args.out, resume=args.resume, max_steps=args.max_steps,
                           progress=not args.no_progress, device=args.device, skip_corrupt=args.skip_corrupt)
            last = result["history"][-1] if result["history"] else {}
            print(json.dumps({"step": result["step"], "checkpoint": result["checkpoint"],
                              "last": {k: round(v, 5) for k, v in last.items() if isinstance(v, float)}}, indent=1))
    except (ExrError, ValueError, FileNotFoundError) as error:
        print(f"model: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:
        if type(error).__name__ != "NonFiniteLoss":
            raise
        print(f"model: {error}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
