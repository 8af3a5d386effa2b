"""The ambiguity experiment's four people as the model sees them: each one's test view (its own
image and its own true x0) as a Conditioning, read from a run's rendered test shards."""
from __future__ import annotations

from pathlib import Path

from dataprep.format.shards import read_shard
from model.data import expand_shards
from model.sample import conditioning_from_example

from .modes import MODES


def load_test_inputs(out: Path, cfg) -> dict:
    """mode -> Conditioning of that person's test view, from ``out``/data/test."""
    conds = {}
    for path in expand_shards(out / "data" / "test"):
        for example in read_shard(path):
            conds[example.meta["scan"]["id"].removeprefix("back_")] = conditioning_from_example(example, cfg)
    missing = set(MODES) - set(conds)
    if missing:
        raise RuntimeError(f"{out / 'data' / 'test'}: no test view of {sorted(missing)}")
    return {name: conds[name] for name in MODES}
