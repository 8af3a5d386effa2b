"""Which loss term moves which network: the gradient norm of every weighted term of the loss on
each of DiffHuman's networks (g, h, f, s), over a few training batches (issue 24).

    .venv/bin/python -m experiments.gradients --checkpoint RUN/checkpoint.pt --shards DATA/train

The terms share g: what g learns from x_t (which h and f need to follow a sample) is decided by
how large the x0 terms' gradients on g are next to the rest. One backward pass per term and
batch, with the batches, t and noise the training loop would draw at that step.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from model.data import expand_shards, make_loader
from model.diffusion import Diffusion
from model.losses import training_losses
from model.sample import load_model
from model.train import step_generator

NETWORKS = ("g", "h", "f", "s")


def term_gradients(model, cfg, shards, batches: int = 8, first_step: int = 0) -> dict:
    """{term: {network: median gradient norm over the batches}} of the *weighted* terms, plus
    "total" (all terms together, before any clipping)."""
    diffusion = Diffusion(cfg.diffusion)
    loader = iter(make_loader(expand_shards(shards), cfg, rank=0, world_size=1, epoch=0, resample=True))
    groups = {name: [p for p in getattr(model, name).parameters()] for name in NETWORKS}
    norms: dict[str, dict[str, list[float]]] = {}
    model.train()
    for k in range(batches):
        batch = next(loader)
        losses = training_losses(model, batch, diffusion, cfg, step_generator(cfg.train.seed, 0, first_step + k))
        weighted = {name: getattr(cfg.loss, name) * value for name, value in losses.items()}
        weighted["total"] = sum(weighted.values())
        for name, value in weighted.items():
            if not value.requires_grad:
                continue
            grads = torch.autograd.grad(value, [p for ps in groups.values() for p in ps], retain_graph=True,
                                        allow_unused=True)
            i = 0
            for network, params in groups.items():
                part = [g for g in grads[i:i + len(params)] if g is not None]
                i += len(params)
                norm = float(torch.sqrt(sum((g ** 2).sum() for g in part))) if part else 0.0
                norms.setdefault(name, {}).setdefault(network, []).append(norm)
    return {name: {network: float(np.median(values)) for network, values in by_net.items()} for name, by_net in norms.items()}


def table(result: dict) -> str:
    lines = ["| term (weighted) | " + " | ".join(NETWORKS) + " |", "|---|" + "---|" * len(NETWORKS)]
    for name, by_net in result.items():
        lines.append(f"| {name} | " + " | ".join(f"{by_net.get(n, 0.0):.4f}" for n in NETWORKS) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    model, cfg = load_model(args.checkpoint, use_ema=False)
    result = term_gradients(model, cfg, args.shards, args.batches)
    print(table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
