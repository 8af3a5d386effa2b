"""The main job end to end on the procedural person, what the README's first command runs:
synth -> render -> verify -> preview -> train the tiny DiffHuman -> sample 3 humans for one view."""
from __future__ import annotations

import time
from importlib import resources
from pathlib import Path

from dataprep.checks.shard_preview import write_dataset_preview
from dataprep.checks.verify import verify_dataset
from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.synth.procedural import write_synth_inputs
from model.config import tiny
from model.sample import from_shard_example, load_model, sample, write_outputs
from model.train import train

# Package data (render_jobs is installed with the project), so the demo runs from any directory.
DEMO_JOB = Path(str(resources.files("render_jobs") / "train_tiny.toml"))


def run_demo(out: Path, job: Path = DEMO_JOB, train_steps: int = 50) -> tuple[dict, bool]:
    """(what was made, whether the dataset rendered and verified clean). ``train_steps`` 0: no
    training and no samples."""
    start = time.perf_counter()
    scans, hdris = write_synth_inputs(out / "inputs")
    dataset = out / "dataset"
    summary = run_job(load_job(job), scans, hdris, dataset, workers=1)
    report = verify_dataset(dataset)
    preview = write_dataset_preview(dataset, out / "preview.png", max_examples=4)
    result = {"dataset": str(dataset), "examples": summary.examples, "failures": len(summary.failures),
              "broken_shards": len(summary.broken_shards), "verify_problems": report.problems,
              "preview": str(out / "preview.png"), "previewed": preview}
    ok = summary.ok and report.ok
    if train_steps > 0 and ok:
        trained = train(tiny(), dataset, out / "run", max_steps=train_steps)
        result["training"] = {"steps": trained["step"], "checkpoint": trained["checkpoint"],
                              "loss_first": round(trained["first"]["loss"], 4),
                              "loss_last": round(trained["last"]["loss"], 4)}
        model, cfg = load_model(trained["checkpoint"])
        cond = from_shard_example(dataset, preview[0], cfg)
        drawn = sample(model, cfg, cond, num_samples=3, steps=20, mesh_resolution=96)
        written = write_outputs(model, cond, drawn, out / "samples")
        result["sampling"] = {"key": cond.key, "out": str(out / "samples"), "meshes": written["meshes"],
                              "seconds_per_sample": round(drawn["seconds"]["per_sample"], 2)}
    result["seconds"] = round(time.perf_counter() - start, 1)
    return result, ok
