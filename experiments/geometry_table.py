"""The geometry table of docs/ambiguity.md: the diffusion model trained once per variant of
experiments.ambiguity.VARIANTS on the same rendered data, and the gains of experiments/gains.py
(does the model follow the back depth, normals and colour that x_t carries?) of each.

    .venv/bin/python -m experiments.geometry_table --out out/geometry --train-steps 2000 --lr 1e-3
    .venv/bin/python -m experiments.geometry_table --out out/geometry --table-only

The first variant renders the data (the full preset's: 96 front views per person); every other
one links to it (`--data-from`). Two variants train side by side (one torch thread each, as the
experiment trains its two models), then their gains are measured one after the other (two
evaluations side by side oversubscribe 2 cores). Every run resumes where it stopped; a finished
one is only measured again. Gains are of the EMA weights, the ones sampling uses, at t = 100:
h's x0_bar ("generated") and the observation set rendered from the implicit surface ("surface").
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import torch

from . import gains
from .ambiguity import VARIANTS

ORDER = tuple(VARIANTS)
T = "100"


def command(out: Path, name: str, first: str, preset: str, steps: int | None, lr: float | None) -> list[str]:
    args = [sys.executable, "-m", "experiments.ambiguity", "--preset", preset, "--out", str(out / name),
            "--variant", name, "--hypothesis", "--train-only"]
    if name != first:
        args += ["--data-from", str(out / first)]
    if steps is not None:
        args += ["--train-steps", str(steps)]
    if lr is not None:
        args += ["--lr", str(lr)]
    return args


def train_variants(out: Path, names: list[str], preset: str, steps: int | None, lr: float | None) -> None:
    first, rest = names[0], names[1:]
    subprocess.run(command(out, first, first, preset, steps, lr), check=True)
    for pair in (rest[i:i + 2] for i in range(0, len(rest), 2)):
        procs = [subprocess.Popen(command(out, name, first, preset, steps, lr), stdout=open(out / f"{name}.log", "a"),
                                  stderr=subprocess.STDOUT) for name in pair]
        for name, proc in zip(pair, procs):
            if proc.wait() != 0:
                raise SystemExit(f"variant {name} failed; see {out / (name + '.log')}; rerun to resume")


def measure(out: Path, name: str, data_run: Path) -> dict:
    """gains.json of one trained variant (generated at every gains.STEPS, surface at t = 100)."""
    path = out / name / "gains.json"
    if not path.is_file():
        torch.set_num_threads(1)
        checkpoint = out / name / "runs" / "diffusion" / "checkpoint.pt"
        result = gains.measure_checkpoint(checkpoint, data_run, surface=True)
        problems = gains.controls_hold(result)
        if problems:
            raise SystemExit(f"{name}: the instrument's controls are off: {'; '.join(problems)}")
        config = json.loads((out / name / "runs" / "diffusion" / "config.json").read_text())
        timing = json.loads((out / name / "runs" / "diffusion" / "training_seconds.json").read_text())
        result["run"] = {"steps": config["train"]["max_steps"], "lr": config["train"]["lr"],
                         "s_per_step": timing["seconds"] / max(1, timing["steps"])}
        path.write_text(json.dumps(result, indent=1))
    return json.loads(path.read_text())


def row(name: str, result: dict) -> list[str]:
    cells = [f"`{name}`", VARIANTS[name][1], str(result["run"]["steps"]), f"{result['run']['lr']:g}"]
    for denoiser in ("generated", "surface"):
        person, swapped = result[denoiser]["person"], result[denoiser]["type"]
        cells += [f"{person['depth'][T]:.2f}", f"{person['normals'][T]:.2f} / {swapped['normals'][T]:.2f}",
                  f"{person['colour'][T]:.2f}"]
    cells.append(f"{result['run']['s_per_step']:.3f}")
    return cells


HEADER = ["variant", "change", "steps", "lr", "x0_bar: depth gain", "normals (person / type swap)", "colour",
          "surface: depth gain", "normals (person / type swap)", "colour", "s / step"]


def table(out: Path) -> str:
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    missing = []
    for name in ORDER:
        path = out / name / "gains.json"
        if not path.is_file():
            missing.append(name)
            continue
        lines.append("| " + " | ".join(row(name, json.loads(path.read_text()))) + " |")
    note = (f"\nGains at t = {T} (experiments/gains.py; EMA weights): 0 ignores x_t, 1 follows it exactly. "
            "Normals: person swap / type swap (only the back normals differ: 0 when normals follow x_t only "
            "through the depth).")
    if missing:
        note += f" Not run yet: {', '.join(missing)}."
    return "\n".join(lines) + "\n" + note + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/geometry"))
    parser.add_argument("--preset", default="full", help="experiments.ambiguity preset (its data and budget)")
    parser.add_argument("--variants", nargs="+", choices=ORDER, default=list(ORDER))
    parser.add_argument("--train-steps", type=int, default=None, help="override the preset's training budget")
    parser.add_argument("--lr", type=float, default=None, help="override the preset's learning rate")
    parser.add_argument("--table-only", action="store_true", help="write table.md from the runs already measured")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        train_variants(args.out, args.variants, args.preset, args.train_steps, args.lr)
        for name in args.variants:
            measure(args.out, name, args.out / args.variants[0])
    text = table(args.out)
    (args.out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
