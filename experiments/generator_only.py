"""The generator-only testbed of docs/ambiguity.md: g and h trained on the x0 loss of the generated
estimate alone (no implicit surface, no rendering: ~0.09 s per step instead of ~0.33), so that
what makes the generator follow the back depth and colour of x_t can be tried in minutes. Prints
the gains (experiments.gains, raw weights, t = 100 and 300) four times per run.

    .venv/bin/python -m experiments.generator_only --data out/geometry/tiny --steps 1000 --set diffusion.low_t_fraction=0.5

--data is an ambiguity run's folder (its data/train and data/test); --set takes dotted config
keys with JSON values, applied to the full preset's tiny-config model (experiments.ambiguity,
variant "tiny").
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from model.config import apply_overrides
from model.data import expand_shards, make_loader
from model.diffhuman import DiffHuman
from model.diffusion import Diffusion
from model.losses import channels_last, masked_x0_mse, timestep_weight, x0_channel_weights

from . import gains
from .ambiguity import PRESETS, model_configs
from .people import load_test_inputs


def overrides(pairs: list[str]) -> dict:
    out: dict = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        *tables, last = key.split(".")
        node = out
        for table in tables:
            node = node.setdefault(table, {})
        node[last] = json.loads(value)
    return out


def run(data: Path, steps: int, seed: int, changes: dict, log=print) -> list[dict]:
    cfg = model_configs(dataclasses.replace(PRESETS["full"], seed=seed, train_steps=steps), "tiny")["diffusion"]
    cfg = apply_overrides(cfg, changes, "--set")
    torch.manual_seed(seed)
    model, diffusion = DiffHuman(cfg), Diffusion(cfg.diffusion)
    params = [*model.g.parameters(), *model.h.parameters()]
    optimizer = torch.optim.AdamW(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    batches = iter(make_loader(expand_shards(data / "data" / "train"), cfg, resample=True))
    conds = load_test_inputs(data, cfg)
    people = ({k: c.x0 for k, c in conds.items()}, {k: c.image for k, c in conds.items()}, conds["plain_blue"].mask)
    generator = torch.Generator().manual_seed(seed)
    start, rows = time.perf_counter(), []
    for step in range(1, steps + 1):
        batch = next(batches)
        x0, mask, image = batch["x0"], batch["mask"], batch["image"]
        t = diffusion.sample_t(x0.shape[0], generator)
        x_t = diffusion.q_sample(x0, t, mask, torch.randn(x0.shape, generator=generator))
        x0_bar = model.generate(model.features(x_t, image, t)[0], t)
        loss = masked_x0_mse(channels_last(x0_bar), channels_last(x0), mask[:, 0] > 0, x0_channel_weights(cfg.observations),
                             timestep_weight(diffusion, t, cfg))
        optimizer.zero_grad()
        loss.backward()
        if cfg.train.grad_clip:
            torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
        optimizer.step()
        if step % max(1, steps // 4) == 0 or step == steps:
            model.eval()
            measured = gains.gains(gains.generated(model), diffusion, *people, steps=(100, 300), draws=4)
            model.train()
            row = {"step": step, "seconds": round(time.perf_counter() - start, 1), "loss": loss.item(),
                   **{f"{kind}_t{t}": measured[kind][t] for kind in gains.TYPES for t in ("100", "300")}}
            rows.append(row)
            log(json.dumps(row))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="an ambiguity run's folder (data/train, data/test)")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON", help="config overrides, e.g. train.lr=1e-3")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    run(args.data, args.steps, args.seed, overrides(args.set))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
