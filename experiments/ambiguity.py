"""The paper's central claims, checked on data that is ambiguous by construction (issue 6).

    .venv/bin/python -m experiments.ambiguity --preset ci   --out out/ambiguity_ci   # tests/experiments/test_ambiguity.py
    .venv/bin/python -m experiments.ambiguity --preset full --out out/ambiguity      # docs/ambiguity.md

Data: four synthetic people that are identical from the front and whose backs come in two
colours and two shapes (dataprep.synth.procedural.write_ambiguous_scans), rendered by `dataprep render`
from the front only (render_jobs/ambiguity_train.toml), plus one fixed front view of each
(render_jobs/ambiguity_test.toml) whose back maps are the four modes. Two models from the same
code and budget: the tiny DiffHuman, and its deterministic ablation (diffusion.deterministic:
no diffusion input, the PHORHUM-like baseline). Then, per test image, N samples drawn with the
paper's default strategy (generate everywhere, render the surface once at the end), and a
comparison of render strategies on the first test image. experiments/modes.py defines how a
back is placed between the modes. Writes results.json, report.md and figures/ under --out.

Every expensive stage keeps its output and is skipped when it is complete, so a killed run
resumes: inputs, renders (dataprep's own resume), training (model train's exact resume, both
models). The evaluation (about two minutes) runs again each time.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.synth.procedural import write_ambiguous_scans, write_synth_hdri
from model import config as model_config
from model import losses, machine
from model.diffusion import Diffusion
from model.metrics import angular_error_deg, psnr
from model.normalise import ALBEDO, NORMALS
from model.sample import load_model, sample
from model.train import train

from . import figures, gains, modes
from .people import load_test_inputs

ROOT = Path(__file__).resolve().parents[1]
TRAIN_JOB = ROOT / "render_jobs" / "ambiguity_train.toml"
TEST_JOB = ROOT / "render_jobs" / "ambiguity_test.toml"
HDRI_SEEDS = (0, 1, 2)                  # three procedural skies (sun direction and colours differ)
STRATEGIES = {"every step": 1, "every 10": 10, "every 25": 25, "final only": 0}
# torch threads, pinned whatever the machine's core count: a run's floats depend on them (the split
# of every parallel reduction), so the same seed gives the same numbers on a 2- and a 16-core machine
# of one CPU model (docs/ambiguity.md, "What differs between machines").
TRAIN_THREADS = 1                        # per training process; the two models train side by side
EVAL_THREADS = 1                         # not 2: beside another busy process, 2 OpenMP threads on 2 cores ran ~10x slower
BEST_OF = (1, 5, 10)
MODELS = ("diffusion", "deterministic")


@dataclass(frozen=True)
class Preset:
    resolution: int         # pixels (both jobs and the model)
    views_per_scan: int     # training views per person (all from the front)
    train_steps: int        # optimiser steps, the same for both models
    lr: float               # AdamW peak learning rate (tiny preset: 3e-4)
    schedule: str           # noise schedule (tiny preset: "linear")
    render_patch: int       # side of the training render patch (tiny preset: 16)
    samples: int            # diffusion samples per test image (final only)
    strategy_samples: int   # samples per render strategy on the first test image
    ddim_steps: int         # DDIM steps of every strategy
    mesh_resolution: int    # marching-cubes grid of the final surface (part of s / sample)
    seed: int = 0           # training seed of both models and base of every sampling seed (the data are fixed)


PRESETS = {
    "ci": Preset(resolution=32, views_per_scan=48, train_steps=800, lr=1e-3, schedule="cosine", render_patch=8,
                 samples=8, strategy_samples=2, ddim_steps=50, mesh_resolution=64),
    "full": Preset(resolution=32, views_per_scan=96, train_steps=3000, lr=1e-3, schedule="cosine", render_patch=8,
                   samples=16, strategy_samples=2, ddim_steps=50, mesh_resolution=128),
}


# The miniature's deviations from the tiny config, each measured on this data (docs/ambiguity.md,
# "Training in which both factors are learned"; the paper's presets keep the paper's settings):
NO_CLIP = {"train": {"grad_clip": 0.0}}             # the paper clips nothing; at 1.0 every step was cut 8-17x
LOW_T = {"diffusion": {"low_t_fraction": 0.5}}      # half the draws of t from U{1..300}: where x_t shows the pack
# Depth over 1/16 m: the backpack's per-pixel difference between the shape modes is then as large as the
# colour modes', so x_t shows both up to the same t; its x0 loss weighed (1/16 / 0.25)^2 = 1/16: its
# errors cost what they cost over 0.25 m, so the unit changes how clearly x_t shows depth and not
# how much depth weighs against albedo and normals (at weight 1/4 depth was read and colour was not).
DEPTH_UNIT_M, DEPTH_WEIGHT = 0.0625, 0.0625
DEPTH = {"observations": {"depth_scale_m": DEPTH_UNIT_M, "depth_loss_weight": DEPTH_WEIGHT}}


def _merge(*changes: dict) -> dict:
    out: dict = {}
    for change in changes:
        for table, values in change.items():
            out.setdefault(table, {}).update(values)
    return out


# The geometry table's rows (experiments/geometry_table.py): name -> (overrides of the tiny config as
# TOML tables, what they are). `default` is what the experiment trains; `tiny` is the tiny config
# unchanged (the default before issue 24); the rest add one change at a time.
VARIANTS = {
    "tiny": ({}, "the tiny config: depth over 0.25 m, t ~ U{1..T}, gradient norm clipped at 1.0 (before issue 24)"),
    "no_clip": (NO_CLIP, "tiny without gradient clipping (the paper)"),
    "generate_x10": (_merge(NO_CLIP, {"loss": {"vlb_generate": 10.0}}), "no_clip + the generated x0 loss weighed 10"),
    "low_t": (_merge(NO_CLIP, LOW_T), "no_clip + half the training t from U{1..300}"),
    "depth_0125": (_merge(NO_CLIP, LOW_T, {"observations": {"depth_scale_m": 0.125}}), "low_t + depth over 0.125 m"),
    "depth_01": (_merge(NO_CLIP, LOW_T, {"observations": {"depth_scale_m": 0.1}}), "low_t + depth over 0.1 m"),
    "depth_00625": (_merge(NO_CLIP, LOW_T, {"observations": {"depth_scale_m": DEPTH_UNIT_M}}),
                    f"low_t + depth over {DEPTH_UNIT_M} m"),
    "depth_00625_w4": (_merge(NO_CLIP, LOW_T, {"observations": {"depth_scale_m": DEPTH_UNIT_M, "depth_loss_weight": 0.25}}),
                       "depth_00625 + its x0 loss weighed 1/4 (depth's spread over the data then the other types')"),
    "default": (_merge(NO_CLIP, LOW_T, DEPTH), f"depth_00625 + its x0 loss weighed {DEPTH_WEIGHT} (its cost over 0.25 m)"),
}


def model_configs(preset: Preset, variant: str = "default") -> dict[str, model_config.Config]:
    """The tiny config at the preset's resolution and budget, changed by the variant, and its
    deterministic ablation."""
    base = model_config.tiny()
    base = dataclasses.replace(
        base, network=dataclasses.replace(base.network, resolution=preset.resolution),
        render=dataclasses.replace(base.render, patch=preset.render_patch),
        diffusion=dataclasses.replace(base.diffusion, schedule=preset.schedule),
        train=dataclasses.replace(base.train, max_steps=preset.train_steps, lr=preset.lr, warmup_steps=100,
                                  checkpoint_every=max(1, preset.train_steps // 8), seed=preset.seed))
    base = model_config.apply_overrides(base, VARIANTS[variant][0], f"variant {variant}")
    return {"diffusion": base,
            "deterministic": dataclasses.replace(base, diffusion=dataclasses.replace(base.diffusion, deterministic=True))}


# ------------------------------------------------------------------------------------- stages

def make_inputs(out: Path) -> tuple[Path, Path]:
    scans, hdri = out / "inputs" / "scans", out / "inputs" / "hdri"
    if not (out / "inputs" / "done").is_file():
        write_ambiguous_scans(scans)
        for seed in HDRI_SEEDS:
            write_synth_hdri(hdri / f"sky_{seed}.exr", seed=seed)
        (out / "inputs" / "done").write_text("")
    test_hdri = _test_hdri(out)
    if not (test_hdri / f"sky_{HDRI_SEEDS[0]}.exr").is_file():
        write_synth_hdri(test_hdri / f"sky_{HDRI_SEEDS[0]}.exr", seed=HDRI_SEEDS[0])
    return scans, hdri


def _test_hdri(out: Path) -> Path:
    """The test views' one sky: every test person under the same light. (hdri = "cycle" over the
    three skies gave every person sky 0 while it used the view index; it now cycles over the
    global example order, so the test job gets a folder holding sky 0 alone: the same examples.)"""
    return out / "inputs" / "hdri_test"


def render(out: Path, preset: Preset, scans: Path, hdri: Path, log) -> dict:
    seconds = {}
    for name, path, views, skies in (("train", TRAIN_JOB, preset.views_per_scan, hdri),
                                     ("test", TEST_JOB, 1, _test_hdri(out))):
        job = load_job(path)
        job = dataclasses.replace(job, image=dataclasses.replace(job.image, resolution=preset.resolution),
                                  camera=dataclasses.replace(job.camera, views_per_scan=views),
                                  output=dataclasses.replace(job.output, examples_per_shard=views))
        start = time.perf_counter()
        summary = run_job(job, scans, skies, out / "data" / name, workers=min(2, os.cpu_count() or 1),
                          progress=False)
        if summary.broken_shards or summary.failures:
            raise RuntimeError(f"rendering {name} failed: {summary.broken_shards or summary.failures}")
        seconds[name] = round(time.perf_counter() - start, 2)
        log(f"render {name}: {summary.examples} examples in {seconds[name]} s")
    return seconds


def _train_one(name: str, cfg, shards: Path, run: Path, threads: int) -> None:
    """One model, in its own process with its own share of the cores. run/training_seconds.json
    sums the seconds of the runs that reached the end (a killed run's steps are redone from its
    last checkpoint on resume and counted then; its lost minutes are not)."""
    torch.set_num_threads(threads)
    record = run / "training_seconds.json"
    spent = json.loads(record.read_text()) if record.is_file() else {"seconds": 0.0, "steps": 0}
    start = time.perf_counter()
    result = train(cfg, shards, run, resume=True, progress=False)
    if result["steps_run"]:
        spent = {"seconds": spent["seconds"] + time.perf_counter() - start,
                 "steps": spent["steps"] + result["steps_run"], "threads": threads}
        record.write_text(json.dumps(spent))


def train_models(out: Path, preset: Preset, log, variant: str = "default", names=MODELS) -> dict:
    """Train both models side by side, one process each (resuming a killed run). Two single-
    threaded trainings beat two after one another with two threads: these small networks
    scale badly across threads (measured at 32 px, patch 8: 13-14 examples/s per process with
    1 thread each, 11.9 for one process with 2 threads). Each uses TRAIN_THREADS threads."""
    configs = {name: cfg for name, cfg in model_configs(preset, variant).items() if name in names}
    threads = TRAIN_THREADS
    context = multiprocessing.get_context("spawn")
    workers = {name: context.Process(target=_train_one, args=(name, cfg, out / "data" / "train", out / "runs" / name,
                                                               threads), name=f"train-{name}")
               for name, cfg in configs.items()}
    for worker in workers.values():
        worker.start()
    for name, worker in workers.items():
        worker.join()
        if worker.exitcode != 0:
            raise RuntimeError(f"training {name} failed (exit code {worker.exitcode}); see {out / 'runs' / name}; "
                               "rerun the same command to resume from its last checkpoint")
    timing = {}
    for name in configs:
        record = out / "runs" / name / "training_seconds.json"
        spent = json.loads(record.read_text()) if record.is_file() else {"seconds": float("nan"), "steps": 0}
        timing[name] = {**spent, "s_per_step": spent["seconds"] / max(1, spent["steps"])}
        log(f"train {name}: {spent['steps']} steps, {spent['seconds']:.0f} s")
    return timing


def channels_last(x: torch.Tensor) -> np.ndarray:
    return losses.channels_last(x).numpy()


def observations(x: torch.Tensor, cfg) -> np.ndarray:
    """Observation sets (B, 14, H, W) in the model's units -> channels last in experiments.modes'
    analysis units (depth over 1 m whatever cfg.observations.depth_scale_m), so that coordinates
    and distances of models with different depth normalisations compare."""
    return modes.analysis_units(channels_last(x), cfg.observations.depth_scale_m)


def ambiguity_check(conds: dict, truth: dict, mask: np.ndarray) -> dict:
    """The four test inputs must agree on everything a model sees: mask, front maps (exactly),
    and the conditioning image (up to path-tracing noise)."""
    first = modes.MODES[0]
    masks = [c.mask[0, 0].numpy() > 0 for c in conds.values()]
    return {"masks_identical": all((m == masks[0]).all() for m in masks),
            "front_maps_max_abs_difference": max(float(np.abs(truth[n][..., modes.FRONT] - truth[first][..., modes.FRONT]).max())
                                                 for n in modes.MODES),
            "image_rms_difference": max(float(np.sqrt(((conds[n].image - conds[first].image)[0].permute(1, 2, 0).numpy()[mask] ** 2).mean()))
                                        for n in modes.MODES),
            "back_rms_between_modes": {f"{a} vs {b}": modes.back_rmse(truth[a], truth[b], mask)
                                       for i, a in enumerate(modes.MODES) for b in modes.MODES[i + 1:]}}


def placement(x: np.ndarray, truth: dict, mask: np.ndarray) -> dict:
    coords = {factor: modes.coordinate(x, truth, mask, factor) for factor in modes.FACTORS}
    reported = {name: modes.coordinate(x, truth, mask, name) for name in modes.REPORTED}
    return {"lambda": coords, "lambda_reported": reported, "mode": modes.classify(coords),
            **modes.distances(x, truth, mask)}


def image_errors(x: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict:
    out = {}
    for side, index in (("front", 0), ("back", 1)):
        a, b = (x[..., ALBEDO[index]] + 1) / 2, (target[..., ALBEDO[index]] + 1) / 2
        out[f"albedo_{side}_psnr"] = psnr(a, b, mask)
        out[f"normal_{side}_angle"] = angular_error_deg(x[..., NORMALS[index]], target[..., NORMALS[index]], mask)
    return out


KINDS = {  # which observation set of a sample is analysed
    "surface": "x0_surface",   # rendered from the reconstructed surface S^(1): the 3D human itself
    "generated": "x0",         # h's last generated estimate x0_bar (what the paper's heat-maps show)
}


def analyse(x: np.ndarray, truth: dict, case: str, mask: np.ndarray) -> dict:
    return {**placement(x, truth, mask), **image_errors(x, truth[case], mask)}


def sampling_seed(preset: Preset, index: int) -> int:
    """The seed of one sampling call: distinct per call and per run seed, independent of batching."""
    return 1_000_003 * preset.seed + index


def evaluate(out: Path, preset: Preset, log, names=MODELS) -> dict:
    """Everything of results.json; with ``names`` = ("diffusion",) (a hypothesis run) the
    deterministic baseline and the render strategies are left out."""
    torch.set_num_threads(EVAL_THREADS)
    torch.manual_seed(preset.seed)
    models = {name: load_model(out / "runs" / name / "checkpoint.pt")[0] for name in names}
    cfg = models["diffusion"].cfg
    conds = load_test_inputs(out, cfg)
    truth = {name: observations(c.x0, cfg)[0] for name, c in conds.items()}
    mask = conds[modes.MODES[0]].mask[0, 0].numpy() > 0
    report = {"preset": dataclasses.asdict(preset), "ambiguity": ambiguity_check(conds, truth, mask),
              "regions": {f: int(modes.factor_region(truth, mask, f).sum()) for f in modes.COORDINATES},
              "mask_pixels": int(mask.sum())}

    # Deterministic baseline: one answer per input (x_t = 0, t = T).
    deterministic, det_x = {}, {}
    for case, cond in conds.items() if "deterministic" in models else ():
        result = sample(models["deterministic"], models["deterministic"].cfg, cond, num_samples=1, steps=1,
                        mesh_resolution=preset.mesh_resolution, render_surface=True)
        det_x[case] = {kind: observations(result[key], cfg)[0] for kind, key in KINDS.items()}
        deterministic[case] = {kind: analyse(det_x[case][kind], truth, case, mask) for kind in KINDS}
    report["deterministic"] = deterministic

    # Diffusion: N samples per input, the paper's default strategy; seeds differ per input.
    per_case, samples_x = {}, {}
    for k, (case, cond) in enumerate(conds.items()):
        start = time.perf_counter()
        result = sample(models["diffusion"], cfg, cond, num_samples=preset.samples, steps=preset.ddim_steps,
                        render_every=0, seed=sampling_seed(preset, 1000 * k), mesh_resolution=preset.mesh_resolution, render_surface=True)
        samples_x[case] = {kind: observations(result[key], cfg) for kind, key in KINDS.items()}
        per_case[case] = {"samples": [{kind: analyse(samples_x[case][kind][i], truth, case, mask) for kind in KINDS}
                                      for i in range(preset.samples)],
                          "seconds_per_sample": result["seconds"]["per_sample"],
                          "variance": {kind: modes.variance_ratio(samples_x[case][kind], mask) for kind in KINDS}}
        log(f"diffusion samples of {case}: {preset.samples} in {time.perf_counter() - start:.1f} s")
    report["diffusion"] = per_case
    report["summary"] = {kind: summarise(per_case, deterministic, kind) for kind in KINDS}
    report["best_of_n"] = {kind: best_of_n_table(per_case, kind) for kind in KINDS}
    report["per_input"] = per_input_coverage(per_case)
    report["gains"] = xt_gains(models["diffusion"], cfg, conds, preset)
    if "deterministic" not in models:
        return report
    report["strategies"] = compare_strategies(models["diffusion"], cfg, conds, truth, mask, preset, log)
    figures.write_all(out / "figures", channels_last(conds[modes.MODES[0]].image)[0], truth, mask, det_x, samples_x,
                      report)
    return report


def summarise(per_case: dict, deterministic: dict, kind: str) -> dict:
    samples = [s[kind] for case in per_case.values() for s in case["samples"]]
    dets = [d[kind] for d in deterministic.values()]
    counts = {name: sum(s["mode"] == name for s in samples) for name in modes.MODES}
    variances = [case["variance"][kind] for case in per_case.values()]
    return {
        "samples": len(samples),
        "mode_fraction": {name: counts[name] / len(samples) for name in modes.MODES},
        "invalid_fraction": sum(s["mode"] is None for s in samples) / len(samples),
        "colour_valid_fraction": sum(modes.side(s["lambda"]["colour"]) is not None for s in samples) / len(samples),
        "shape_valid_fraction": sum(modes.side(s["lambda"]["shape"]) is not None for s in samples) / len(samples),
        "colour_fraction_red": sum(s["lambda"]["colour"] > 0.5 for s in samples) / len(samples),
        "shape_fraction_pack": sum(s["lambda"]["shape"] > 0.5 for s in samples) / len(samples),
        "diffusion_nearest_rmse": float(np.mean([s["nearest_rmse"] for s in samples])),
        "diffusion_mean_rmse": float(np.mean([s["mean_rmse"] for s in samples])),
        "deterministic_nearest_rmse": float(np.mean([d["nearest_rmse"] for d in dets])) if dets else None,
        "deterministic_mean_rmse": float(np.mean([d["mean_rmse"] for d in dets])) if dets else None,
        "deterministic_lambda": {f: float(np.mean([d["lambda"][f] for d in dets])) if dets else None
                                 for f in modes.FACTORS},
        "variance": {name: {side: float(np.mean([v[name][side] for v in variances])) for side in ("front", "back", "ratio")}
                     for name in variances[0]},
    }


GOAL_FRACTION = 0.25    # issue 16: each back shape and each colour in at least a quarter of every input's samples


def per_input_coverage(per_case: dict) -> dict:
    """Per test input and observation kind, the fraction of its samples on each side of each factor
    (within modes.TOLERANCE of that end), and whether every input reaches GOAL_FRACTION on all four
    sides: samples of both back shapes and both colours for every input."""
    out = {}
    for kind in KINDS:
        rows = {}
        for case, entry in per_case.items():
            samples = [s[kind] for s in entry["samples"]]
            rows[case] = {f"{factor}_{value}": sum(modes.side(s["lambda"][factor]) == end for s in samples) / len(samples)
                          for factor in modes.FACTORS for end, value in enumerate(modes.FACTOR_VALUES[factor])}
        out[kind] = {"inputs": rows,
                     "goal_met": all(v >= GOAL_FRACTION for row in rows.values() for v in row.values()),
                     "min_shape_side": min(min(r["shape_plain"], r["shape_pack"]) for r in rows.values()),
                     "min_colour_side": min(min(r["colour_blue"], r["colour_red"]) for r in rows.values())}
    return out


def best_of_n_table(per_case: dict, kind: str) -> dict:
    """Best-of-N (first N seeds) and the mean over all samples, averaged over the test inputs;
    each input's own back is the ground truth, so only a sample in the right mode scores well."""
    metrics = {"albedo_front_psnr": True, "albedo_back_psnr": True, "normal_front_angle": False, "normal_back_angle": False}
    table = {}
    for name, higher in metrics.items():
        row = {f"best_of_{n}": float(np.mean([modes.best_of_n([s[kind][name] for s in case["samples"]], n, higher)
                                              for case in per_case.values()]))
               for n in BEST_OF if all(n <= len(case["samples"]) for case in per_case.values())}
        row["mean"] = float(np.mean([s[kind][name] for case in per_case.values() for s in case["samples"]]))
        table[name] = row
    return table


SURFACE_GAIN_STEPS = (100,)    # the rendered surface's gains: one t (each t is 24 traces of 8 views)


def xt_gains(model, cfg, conds: dict, preset: Preset) -> dict:
    """experiments.gains on this run's four test people: per observation type, how much h's x0_bar
    (at gains.STEPS) and the rendered surface (at SURFACE_GAIN_STEPS) follow the back that x_t
    carries, beside the instrument's controls, which must read 1, 0 and depth only
    (``control_problems`` lists any that do not)."""
    first = conds[modes.MODES[0]]
    people = ({k: c.x0 for k, c in conds.items()}, {k: c.image for k, c in conds.items()}, first.mask)
    diffusion, seed = Diffusion(cfg.diffusion), sampling_seed(preset, 5000)
    result = gains.instrument({"generated": gains.generated(model)}, diffusion, *people, seed=seed)
    result.update(gains.instrument({"surface": gains.rendered(model, first)}, diffusion, *people, seed=seed,
                                   steps=SURFACE_GAIN_STEPS, with_controls=False))
    result["control_problems"] = gains.controls_hold(result)
    return result


def compare_strategies(model, cfg, conds, truth, mask, preset: Preset, log) -> dict:
    """s / sample and quality per render strategy, same seeds, on the first test input."""
    case = modes.MODES[0]
    out = {}
    for label, every in STRATEGIES.items():
        result = sample(model, cfg, conds[case], num_samples=preset.strategy_samples, steps=preset.ddim_steps,
                        render_every=every, seed=sampling_seed(preset, 77), mesh_resolution=preset.mesh_resolution, render_surface=True)
        xs = observations(result["x0_surface"], cfg)
        rows = [placement(x, truth, mask) for x in xs]
        # Back albedo error to the nearest mode (albedo units, [0, 1]): the back is ambiguous, so
        # the right target is whichever mode the sample chose; front albedo against the truth.
        nearest = [float(np.sqrt(np.mean(((x[..., ALBEDO[1]] - truth[r["nearest"]][..., ALBEDO[1]])[mask] / 2) ** 2)))
                   for x, r in zip(xs, rows)]
        out[label] = {"render_every": every, "seconds_per_sample": result["seconds"]["per_sample"],
                      # render passes: the loop's render steps; final only renders the surface once
                      "render_passes": max(1, sum(step["render"] for step in result["steps"])),
                      "back_albedo_rmse_nearest_mode": float(np.mean(nearest)),
                      "albedo_front_psnr": float(np.mean([image_errors(x, truth[case], mask)["albedo_front_psnr"] for x in xs])),
                      "valid_fraction": float(np.mean([r["mode"] is not None for r in rows]))}
        log(f"strategy {label}: {out[label]['seconds_per_sample']:.2f} s / sample")
    out["speedup_final_only_vs_every_step"] = out["every step"]["seconds_per_sample"] / out["final only"]["seconds_per_sample"]
    return out


def link_data(out: Path, source: Path) -> None:
    """A hypothesis run trains on the data of another run (same preset): out/inputs and out/data
    become links to source's, which must be complete (run that one first)."""
    for name in ("inputs", "data"):
        target, link = (Path(source) / name).resolve(), out / name
        if not (target / "done" if name == "inputs" else target / "train" / "manifest.json").exists():
            raise SystemExit(f"--data-from {source}: its {name} are not complete; run it first")
        if link.is_symlink() and link.resolve() == target:
            continue
        if link.exists() or link.is_symlink():
            raise SystemExit(f"{link} exists and is not a link to {target}")
        link.symlink_to(target, target_is_directory=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="full")
    parser.add_argument("--out", type=Path, default=Path("out/ambiguity"))
    parser.add_argument("--train-steps", type=int, default=None, help="override the preset's training budget")
    parser.add_argument("--lr", type=float, default=None, help="override the preset's learning rate")
    parser.add_argument("--seed", type=int, default=None,
                        help="training and sampling seed (default 0; the rendered data do not change)")
    parser.add_argument("--variant", choices=sorted(VARIANTS), default="default",
                        help="a geometry-table hypothesis (docs/ambiguity.md): one config change")
    parser.add_argument("--hypothesis", action="store_true",
                        help="train and score the diffusion model only (no baseline, no render strategies)")
    parser.add_argument("--data-from", type=Path, default=None,
                        help="use the rendered inputs and data of this earlier run of the same preset")
    parser.add_argument("--train-only", action="store_true",
                        help="stop after training (run again without it to evaluate)")
    args = parser.parse_args(argv)
    preset = PRESETS[args.preset]
    if args.train_steps is not None:
        preset = dataclasses.replace(preset, train_steps=args.train_steps)
    if args.seed is not None:
        preset = dataclasses.replace(preset, seed=args.seed)
    if args.lr is not None:
        preset = dataclasses.replace(preset, lr=args.lr)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    log = lambda message: print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)  # noqa: E731
    start = time.perf_counter()
    names = ("diffusion",) if args.hypothesis else MODELS
    if args.data_from is not None:
        link_data(out, args.data_from)
        render_seconds = "shared with " + str(args.data_from)
    else:
        scans, hdri = make_inputs(out)
        render_seconds = render(out, preset, scans, hdri, log)
    training = train_models(out, preset, log, args.variant, names)
    if args.train_only:
        return 0
    report = evaluate(out, preset, log, names)
    report["variant"] = {"name": args.variant, "what": VARIANTS[args.variant][1]}
    report["seconds"] = {"render": render_seconds, "training": training,
                         "this_run_total": round(time.perf_counter() - start, 1)}
    report["machine"] = machine.describe()
    (out / "results.json").write_text(json.dumps(report, indent=1, default=float))
    (out / "report.md").write_text(figures.markdown_report(report))
    log(f"wrote {out / 'results.json'} and {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
