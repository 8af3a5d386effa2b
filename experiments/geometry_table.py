"""The geometry table of docs/ambiguity.md: the ambiguity experiment's full preset once per
hypothesis (experiments.ambiguity.VARIANTS), one config change at a time, and a table of what
each measured.

    .venv/bin/python -m experiments.geometry_table --out out/geometry      # ~2 h on 2 cores

`default` runs first and in full (both models, the render strategies, the figures); every other
variant trains the diffusion model alone on default's rendered data (`--hypothesis --data-from`),
two variants side by side (one torch thread each, as the experiment trains its two models), then
evaluates them one after the other: two 2-thread evaluations side by side ran ~10x slower than
one (OpenMP threads oversubscribing 2 cores), and running them in turn changes no float.
Every run resumes where it stopped, so a killed table continues; `--table-only` rewrites
table.md from the runs' results.json without training.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from .ambiguity import GOAL_FRACTION, VARIANTS

ORDER = ("first_wave", "depth_scale", "type_average", "default", "min_snr", "wide")
KINDS = {"surface": "3D sample (surface rendered)", "generated": "x0_bar"}


def run_variants(out: Path, preset: str, names: list[str]) -> None:
    def command(name):
        args = [sys.executable, "-m", "experiments.ambiguity", "--preset", preset, "--out", str(out / name)]
        if name != "default":
            args += ["--variant", name, "--hypothesis", "--data-from", str(out / "default")]
        return args

    if "default" in names:
        subprocess.run(command("default"), check=True)
    rest = [name for name in names if name != "default"]
    for pair in (rest[i:i + 2] for i in range(0, len(rest), 2)):
        procs = [subprocess.Popen(command(name) + ["--train-only"], stdout=open(out / f"{name}.log", "a"),
                                  stderr=subprocess.STDOUT) for name in pair]
        for name, proc in zip(pair, procs):
            if proc.wait() != 0:
                raise SystemExit(f"variant {name} failed; see {out / (name + '.log')}; rerun to resume")
        for name in pair:        # training is complete: this run only evaluates
            with open(out / f"{name}.log", "a") as log:
                if subprocess.run(command(name), stdout=log, stderr=subprocess.STDOUT).returncode != 0:
                    raise SystemExit(f"variant {name} failed; see {out / (name + '.log')}; rerun to resume")


def row(name: str, results: dict) -> list[str]:
    s, per = results["summary"], results["per_input"]
    xt = results["xt_response"]
    cells = [f"`{name}`", VARIANTS[name][1]]
    for kind in KINDS:
        cells += [f"{s[kind]['shape_valid_fraction']:.2f}", f"{s[kind]['shape_fraction_pack']:.2f}",
                  f"{per[kind]['min_shape_side']:.2f}", f"{s[kind]['colour_valid_fraction']:.2f}",
                  f"{per[kind]['min_colour_side']:.2f}", "yes" if per[kind]["goal_met"] else "no"]
    cells += [" / ".join(f"{xt[t].get('shape_response', float('nan')):.2f}" for t in xt),
              " / ".join(f"{xt[t]['response']:.2f}" for t in xt)]
    front = results["best_of_n"]["surface"]["albedo_front_psnr"]["mean"]
    cells.append(f"{front:.2f}")
    training = results["seconds"]["training"]["diffusion"]
    cells.append(f"{training['s_per_step']:.3f}")
    return cells


def table(out: Path) -> str:
    header = ["variant", "change"]
    for kind in KINDS.values():
        header += [f"{kind}: shape valid", "pack", "min per input (plain, pack)", "colour valid",
                   "min per input (blue, red)", "goal"]
    header += ["x_t shape response (t = 100 / 300 / 500)", "x_t colour response",
               "3D sample front albedo PSNR (dB, mean)", "s / step"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    missing = []
    for name in ORDER:
        path = out / name / "results.json"
        if not path.is_file():
            missing.append(name)
            continue
        lines.append("| " + " | ".join(row(name, json.loads(path.read_text()))) + " |")
    note = (f"\nShape valid: fraction of all samples whose shape coordinate is within 0.25 of plain (0) or pack (1); "
            f"pack: fraction with coordinate > 0.5; min per input: the smallest, over the four test inputs, of the "
            f"fraction of that input's samples near each end; goal: every input has both shapes and both colours "
            f"in at least {GOAL_FRACTION:.0%} of its samples.")
    if missing:
        note += f" Not run yet: {', '.join(missing)}."
    return "\n".join(lines) + "\n" + note + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/geometry"))
    parser.add_argument("--preset", default="full", help="experiments.ambiguity preset (ci for a quick check)")
    parser.add_argument("--variants", nargs="+", choices=ORDER, default=list(ORDER))
    parser.add_argument("--table-only", action="store_true", help="write table.md from the runs already done")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        run_variants(args.out, args.preset, args.variants)
    text = table(args.out)
    (args.out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
