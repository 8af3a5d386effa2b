"""What subnormal floats cost on this CPU: f's activation and a whole tiny training step, with
model.fields.SharpSoftplus (never makes subnormals) against torch's Softplus(beta=100).

    .venv/bin/python benchmarks/denormals.py            # ~2 min on 2 cores

On an Intel Xeon each operation on a subnormal takes a microcode assist. The 2-core Xeon CI has
run on trained the tiny config ~2x slower than the 2-core AMD EPYC before this was fixed, and this
was the largest part of it there (docs/ambiguity.md, "What differs between machines"). Both variants give the same
weights (tests/model/test_networks.py); this script only times them, one torch thread, same data.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path

import torch

from model import fields
from model.config import tiny
from model.machine import cpu_model

from training import render_dataset, seconds_per_step  # this folder is on sys.path when run as a script

ACTIVATIONS = {"SharpSoftplus": lambda: fields.SharpSoftplus(beta=100), "torch Softplus": lambda: torch.nn.Softplus(beta=100)}


def activation_us(make, repeats: int = 200) -> float:
    """Microseconds per call on a (2, 1024, 64) pre-activation like f's (N(0, 0.5): ~20% below -0.87)."""
    x = torch.randn(2, 1024, 64, generator=torch.Generator().manual_seed(0)) * 0.5
    act = make()
    act(x)
    start = time.perf_counter()
    for _ in range(repeats):
        act(x)
    return (time.perf_counter() - start) / repeats * 1e6


def training_s_per_step(make, dataset: Path, out: Path, steps: int) -> float:
    original = fields.SDFField.__init__

    def patched(self, cfg):  # the same network, only the activation object differs
        original(self, cfg)
        self.act = make()

    fields.SDFField.__init__ = patched
    try:
        cfg = tiny()
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, log_every=10 ** 9))
        shutil.rmtree(out, ignore_errors=True)
        return seconds_per_step(cfg, dataset, out, steps, "cpu")["s_per_step"]
    finally:
        fields.SDFField.__init__ = original


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp())
    try:
        dataset = render_dataset(work, tiny().network.resolution)
        rows = {name: {"activation_us": round(activation_us(make), 1),
                       "train_s_per_step": training_s_per_step(make, dataset, work / "run", args.steps)}
                for name, make in ACTIVATIONS.items()}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    ours, theirs = rows["SharpSoftplus"], rows["torch Softplus"]
    print(f"CPU: {cpu_model()}, torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()}), 1 thread")
    print("| f's activation | us per call (2x1024x64) | tiny training s/step |")
    print("|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {row['activation_us']} | {row['train_s_per_step']} |")
    ratios = {"activation": theirs["activation_us"] / ours["activation_us"],
              "training_step": theirs["train_s_per_step"] / ours["train_s_per_step"]}
    print(f"torch Softplus / SharpSoftplus: activation {ratios['activation']:.2f}x, "
          f"training step {ratios['training_step']:.2f}x")
    if args.json:
        args.json.write_text(json.dumps({"cpu_model": cpu_model(), "rows": rows, "ratios": ratios}, indent=1))


if __name__ == "__main__":
    main()
