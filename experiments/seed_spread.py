"""The ambiguity experiment at several seeds: the spread of every figure the CI test asserts on.

    .venv/bin/python -m experiments.seed_spread --preset ci --seeds 0 1 2 3 4 5 --out out/ambiguity_seeds

Runs `python -m experiments.ambiguity --preset P --seed S --out OUT/seed_S` for each seed, one
after the other (each run already uses both cores; a killed study resumes: every run resumes its
own stages and finished runs are kept), then writes OUT/spread.md (one row per seed with the CPU it
ran on and its wall time, then min / mean / max of each figure) and OUT/spread.json. The figures are
experiments.claims.figures, the same numbers tests/test_ambiguity.py asserts on; docs/ambiguity.md
holds the table of the study the thresholds were set from.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from . import claims

ROOT = Path(__file__).resolve().parents[1]


def run_seed(preset: str, seed: int, out: Path) -> dict:
    results = out / "results.json"
    if not results.is_file():
        subprocess.run([sys.executable, "-m", "experiments.ambiguity", "--preset", preset, "--seed", str(seed),
                        "--out", str(out)], cwd=ROOT, check=True)
    return json.loads(results.read_text())


def table(rows: dict[int, dict]) -> str:
    names = list(next(iter(rows.values()))["figures"])
    lines = ["| seed | CPU | wall s | " + " | ".join(names) + " |", "|---" * (len(names) + 3) + "|"]
    for seed, row in rows.items():
        lines.append(f"| {seed} | {row['cpu_model']} | {row['wall_s']:.0f} | "
                     + " | ".join(f"{row['figures'][n]:.3f}" for n in names) + " |")
    for label, pick in (("min", min), ("mean", lambda v: sum(v) / len(v)), ("max", max)):
        lines.append(f"| {label} | | {pick([r['wall_s'] for r in rows.values()]):.0f} | "
                     + " | ".join(f"{pick([r['figures'][n] for r in rows.values()]):.3f}" for n in names) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="ci")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    parser.add_argument("--out", type=Path, default=Path("out/ambiguity_seeds"))
    args = parser.parse_args(argv)
    rows = {}
    for seed in args.seeds:
        results = run_seed(args.preset, seed, args.out / f"seed_{seed}")
        rows[seed] = {"cpu_model": results["machine"]["cpu_model"], "wall_s": results["seconds"]["this_run_total"],
                      "figures": claims.figures(results), "machine": results["machine"]}
    (args.out / "spread.json").write_text(json.dumps(rows, indent=1))
    (args.out / "spread.md").write_text(table(rows))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
