"""Summary statistics of a rendered dataset for the CI regression (tests/test_regression.py), for
each of its jobs (JOBS): maps, points, each example's camera and lighting metadata, and the
manifest's shards and examples.

Regenerate the committed references after an intended change of convention or quality with

    .venv/bin/python tests/regression/stats.py --write            # every job; --job NAME for one

and say in the commit why the numbers moved. This is change detection: correctness is proven
by the closed-form tests (spheres, boxes, furnace, independent texture lookups), not here.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from dataprep.format.schema import OBSERVATION_LAYERS
from dataprep.format.shards import read_shard

ROOT = Path(__file__).resolve().parents[2]
JOBS = ("ci_tiny",     # the fixed paths: perspective, yaw 0 / 180, no jitter, fixed light, cycled HDRIs
        "ci_varied")   # what ci_tiny switches off: orthographic, yaw/pitch/roll jitter, random light, ev, decimation
POOL = 8  # low-resolution reference: the map averaged over POOL x POOL blocks


def reference_path(job: str) -> Path:
    return Path(__file__).with_name(f"{job}_reference.json")


def render_job(job: str, out: Path) -> Path:
    from dataprep.jobs.execute import run_job
    from dataprep.jobs.spec import load_job
    from dataprep.synth.procedural import write_synth_inputs

    scans, hdris = write_synth_inputs(out / "inputs")
    summary = run_job(load_job(ROOT / "render_jobs" / f"{job}.toml"), scans, hdris, out / "dataset",
                      workers=0, progress=False)
    if not summary.ok:
        raise RuntimeError(f"{job} render failed: {summary.failures or summary.broken_shards}")
    return out / "dataset"


def _rounded(value):
    return np.round(np.asarray(value, float), 5).tolist()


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
            meta, hdri = example.meta, example.meta["hdri"] or {}
            entry["meta"] = {"K": _rounded(meta["camera"]["K"]), "cam_to_world": _rounded(meta["camera"]["cam_to_world"]),
                             "model": meta["camera"]["model"], "hdri_id": hdri.get("id"),
                             "view": _rounded([meta["view"][k] for k in ("yaw_deg", "pitch_deg", "roll_deg", "fov_deg",
                                                                         "rotation_deg", "ev")]),
                             "hdri_scale": _rounded(hdri.get("scale", 0.0)), "scan_faces": meta["scan"]["faces"]}
            stats[example.key] = entry
    return stats


def manifest_stats(dataset: Path) -> dict:
    manifest = json.loads((dataset / "manifest.json").read_text())
    return {"num_examples": manifest["num_examples"], "failures": manifest["failures"],
            "shards": {s["name"]: {"count": s["count"], "examples": s["examples"]} for s in manifest["shards"]}}


def job_stats(job: str, out: Path) -> dict:
    dataset = render_job(job, out)
    return {"examples": dataset_stats(dataset), "manifest": manifest_stats(dataset)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="overwrite the committed reference(s)")
    parser.add_argument("--job", choices=JOBS, help="one job (default: all)")
    args = parser.parse_args()
    for job in [args.job] if args.job else JOBS:
        with tempfile.TemporaryDirectory() as tmp:
            stats = job_stats(job, Path(tmp))
        text = json.dumps(stats, indent=1, sort_keys=True)
        if args.write:
            reference_path(job).write_text(text + "\n")
            print(f"wrote {reference_path(job)}")
        else:
            print(text[:2000])


if __name__ == "__main__":
    main()
