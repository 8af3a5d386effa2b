"""Summary statistics of a rendered dataset for the CI regression (tests/test_regression.py).

Regenerate the committed reference after an intended change of convention or quality with

    .venv/bin/python tests/regression/stats.py --write

and say in the commit why the numbers moved. This is change detection: correctness is proven
by the closed-form tests (spheres, boxes, furnace, independent texture lookups), not here.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from dataprep.schema import OBSERVATION_LAYERS
from dataprep.shards import read_shard

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = Path(__file__).with_name("ci_tiny_reference.json")
POOL = 8  # low-resolution reference: the map averaged over POOL x POOL blocks


def render_ci_tiny(out: Path) -> Path:
    from dataprep.execute import run_job
    from dataprep.jobs import load_job
    from dataprep.synth import write_synth_inputs

    scans, hdris = write_synth_inputs(out / "inputs")
    summary = run_job(load_job(ROOT / "render_jobs" / "ci_tiny.toml"), scans, hdris, out / "dataset",
                      workers=0, progress=False)
    if not summary.ok:
        raise RuntimeError(f"ci_tiny render failed: {summary.failures or summary.broken_shards}")
    return out / "dataset"


def _pooled(image: np.ndarray) -> list:
    h, w, c = image.shape
    return image.reshape(h // POOL, POOL, w // POOL, POOL, c).mean(axis=(1, 3)).round(5).tolist()


def dataset_stats(dataset: Path) -> dict:
    stats = {}
    for shard in sorted(dataset.glob("shard-*.tar")):
        for example in read_shard(shard):
            layers, mask = example.layers, example.layers["mask"][..., 0] > 0
            entry = {"mask_area": int(mask.sum()),
                     "depth_order": float(np.mean(layers["depth_back"][mask] >= layers["depth_front"][mask])),
                     "maps": {}}
            for layer in (*OBSERVATION_LAYERS, ):
                values = layers[layer.name][mask]
                entry["maps"][layer.name] = {"mean": values.mean(0).round(5).tolist(),
                                             "min": values.min(0).round(5).tolist(),
                                             "max": values.max(0).round(5).tolist(),
                                             "pooled": _pooled(layers[layer.name])}
            rgb = layers["rgb"]
            entry["maps"]["rgb"] = {"mean": rgb.reshape(-1, 4).mean(0).round(5).tolist(),
                                    "min": rgb.reshape(-1, 4).min(0).round(5).tolist(),
                                    "max": rgb.reshape(-1, 4).max(0).round(5).tolist(),
                                    "pooled": _pooled(rgb)}
            entry["points"] = {"inside_fraction": float(example.points["near_inside"].mean().round(5)),
                               "surface_albedo_mean": example.points["surface_albedo"].mean(0).round(5).tolist()}
            stats[example.key] = entry
    return stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help=f"overwrite {REFERENCE.name}")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        stats = dataset_stats(render_ci_tiny(Path(tmp)))
    text = json.dumps(stats, indent=1, sort_keys=True)
    if args.write:
        REFERENCE.write_text(text + "\n")
        print(f"wrote {REFERENCE}")
    else:
        print(text[:2000])


if __name__ == "__main__":
    main()
