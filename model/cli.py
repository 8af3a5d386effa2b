"""`model` command line. Thin: parses arguments and calls library functions.

    model inspect out/demo/examples/synth_person_v000.exr
"""
from __future__ import annotations

import argparse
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
    args = parser.parse_args(argv)
    try:
        for path in args.exr:
            print(inspect(path))
    except ExrError as error:
        print(f"model: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
