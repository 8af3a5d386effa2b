"""The training loop: `model train --shards DIR --config tiny --out RUN_DIR [--resume]`.

One process needs no launcher; `torchrun --nproc_per_node N -m model.cli train ...` runs DDP.
Everything a step draws (t, noise, patches, dropout) comes from a generator seeded by
(seed, rank, step), and the data stream of epoch e (checkpoint_every steps) from (seed, e),
so a run resumed from a checkpoint continues exactly as if it had not stopped.
"""
from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from . import dist as distributed
from .config import Config, config_from_dict
from .data import expand_shards, make_loader
from .diffhuman import DiffHuman
from .diffusion import Diffusion
from .ema import EMA
from .checkpoint import CHECKPOINT, load_checkpoint, save_checkpoint
from .losses import Objective, weighted_total

class NonFiniteLoss(RuntimeError):
    pass


def step_generator(seed: int, rank: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + rank * 10_007 + step) % (2 ** 63))


def lr_at(step: int, cfg: Config) -> float:
    """Linear warm-up to lr, then cosine decay to 10% of lr at max_steps."""
    tc = cfg.train
    if step < tc.warmup_steps:
        return tc.lr * (step + 1) / tc.warmup_steps
    progress = min(1.0, (step - tc.warmup_steps) / max(1, tc.max_steps - tc.warmup_steps))
    return tc.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))


def train(cfg: Config, shards, out: Path, *, resume: bool = False, max_steps: int | None = None,
          progress: bool = True, device: str | None = None, skip_corrupt: bool = False,
          on_step: Callable[[dict], None] | None = None) -> dict:
    """Train (or resume) a run in ``out``. Each step's record (loss terms, lr, grad norm, throughput)
    goes to metrics.jsonl every ``train.log_every`` steps and, when given, to ``on_step``; none is
    kept here (the paper's 500k steps would be 500k records). Returns the final step, the steps
    this call ran, its first and last records, the checkpoint path, the rank and a digest of the
    parameters."""
    dist = distributed.setup(device)
    out = Path(out)
    torch.manual_seed(cfg.train.seed + dist.rank)
    np.random.seed(cfg.train.seed + dist.rank)
    model = DiffHuman(cfg).to(dist.device)
    ema = EMA(model, cfg.train.ema_decay)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    step = 0
    checkpoint = out / CHECKPOINT
    if resume and checkpoint.is_file():
        state = load_checkpoint(checkpoint)
        torch.set_rng_state(state["rng_torch"])
        np.random.set_state(("MT19937", state["rng_numpy_keys"].numpy().astype(np.uint32),
                             int(state["rng_numpy_pos"]), 0, 0.0))
        saved = json.loads(state["config"])
        config_from_dict(saved, str(checkpoint))   # an older checkpoint is refused with the reason
        if saved != json.loads(json.dumps(cfg.to_dict())):
            raise ValueError(f"{checkpoint}: was trained with another config; resume with the same one")
        model.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        optimizer.load_state_dict(state["optimizer"])
        step = int(state["step"])
    # Refused before anything is written: a resume with another config (above), then no shards.
    shard_paths = expand_shards(shards)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    diffusion = Diffusion(cfg.diffusion)
    objective = Objective(model, diffusion, cfg)
    objective = DistributedDataParallel(objective) if dist.enabled else objective
    total_steps = max_steps if max_steps is not None else cfg.train.max_steps
    epoch_steps = cfg.train.checkpoint_every
    log_path = out / "metrics.jsonl"
    if dist.is_main:
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1, sort_keys=True) + "\n")
    board = _tensorboard(out) if dist.is_main else None
    first = last = None
    steps_run = 0
    bar = tqdm(total=total_steps, initial=step, unit="step", disable=not (progress and dist.is_main))
    start = time.perf_counter()
    finished = False
    try:
        while step < total_steps:
            epoch = step // epoch_steps
            loader = make_loader(shard_paths, cfg, rank=dist.rank, world_size=dist.world_size, epoch=epoch,
                                 resample=True,  # an endless stream per epoch: steps, not passes, count
                                 skip_corrupt=skip_corrupt)
            batches = iter(loader)
            for _ in range(step - epoch * epoch_steps):  # resume inside an epoch: skip what was done
                next(batches)
            while step < min(total_steps, (epoch + 1) * epoch_steps):
                batch = {k: v.to(dist.device) if torch.is_tensor(v) else v for k, v in next(batches).items()}
                for group in optimizer.param_groups:
                    group["lr"] = lr_at(step, cfg)
                losses = objective(batch, step_generator(cfg.train.seed, dist.rank, step))
                for name, value in losses.items():
                    if not torch.isfinite(value):
                        raise NonFiniteLoss(f"loss term {name!r} is {value.item()} at step {step} "
                                            f"(examples {batch['key']}); the run stops here, "
                                            f"the last checkpoint is {checkpoint}")
                total = weighted_total(losses, cfg)
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                # grad_clip 0: no clipping (the paper mentions none); the norm is logged either way.
                grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip or math.inf)
                optimizer.step()
                ema.update(model, step)
                step += 1
                record = {"step": step, "loss": total.item(), "lr": lr_at(step - 1, cfg),
                          "grad_norm": float(grad_norm), **{k: v.item() for k, v in losses.items()},
                          "examples_per_s": step * cfg.train.batch_size * dist.world_size /
                          max(1e-9, time.perf_counter() - start)}
                first, last, steps_run = first or record, record, steps_run + 1
                if on_step is not None:
                    on_step(record)
                if dist.is_main and (step % cfg.train.log_every == 0 or step == total_steps):
                    with open(log_path, "a") as f:
                        f.write(json.dumps(record) + "\n")
                    if board is not None:
                        for name, value in record.items():
                            if name != "step":
                                board.add_scalar(f"train/{name}", value, step)
                bar.update(1)
                bar.set_postfix(loss=f"{record['loss']:.4f}")
                if dist.is_main and (step % cfg.train.checkpoint_every == 0 or step == total_steps):
                    save_checkpoint(checkpoint, model, ema, optimizer, step, cfg)
        finished = True
    finally:
        bar.close()
        if board is not None:
            board.close()
        distributed.teardown()
        # A run refused before its first step (shards at another resolution, a corrupt first
        # example) leaves no folder behind that it created itself.
        if not finished and created and steps_run == 0 and dist.is_main:
            shutil.rmtree(out, ignore_errors=True)
    return {"step": step, "steps_run": steps_run, "first": first, "last": last, "checkpoint": str(checkpoint),
            "rank": dist.rank, "param_sha256": parameter_digest(model)}


def _tensorboard(out: Path):
    """A TensorBoard writer when tensorboard is installed (it is optional), else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tensorboard"))


def parameter_digest(model: torch.nn.Module) -> str:
    """sha256 of every parameter's bytes, in order: equal digests mean bit-identical weights."""
    import hashlib
    digest = hashlib.sha256()
    for p in model.parameters():
        digest.update(p.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()

