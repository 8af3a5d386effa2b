"""A run's checkpoint: one atomic file with the weights, their EMA, the optimiser, the step, the
config and the RNG states, so that training resumes exactly and sampling needs nothing else."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from .config import Config
from .ema import EMA

CHECKPOINT = "checkpoint.pt"   # in the run folder


def save_checkpoint(path: Path, model, ema: EMA, optimizer, step: int, cfg: Config) -> None:
    """Atomic: written to a temporary file, then renamed. Loads with torch.load(weights_only=True)."""
    _, keys, position, *_ = np.random.get_state()
    # The data position is the step itself: the stream of epoch e is a function of (seed, e) and
    # each step's draws of (seed, rank, step), so nothing else is needed to continue exactly.
    state = {"model": model.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
             "step": torch.tensor(step), "config": json.dumps(cfg.to_dict(), sort_keys=True),
             "rng_torch": torch.get_rng_state(), "rng_numpy_keys": torch.from_numpy(keys.astype(np.int64)),
             "rng_numpy_pos": torch.tensor(int(position))}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)
