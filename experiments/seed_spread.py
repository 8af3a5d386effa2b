"""The ambiguity experiment at several seeds: the spread of every figure the CI test asserts on.

    .venv/bin/python -m experiments.seed_spread --preset ci --seeds 0 1 2 3 4 5 --out out/ambiguity_seeds

Runs `python -m experiments.ambiguity --preset P --seed S --out OUT/seed_S` for each seed, one
after the other (each run already uses both cores; a killed study resumes: every run resumes its
own stages and finished runs are kept), then writes OUT/spread.md (one row per seed with the CPU it
ran on and its wall time, then min / mean / max of each figure) and OUT/spread.json. The figures are
experiments.claims.figures, the same numbers tests/experiments/test_ambiguity.py asserts on; docs/ambiguity.md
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


def run_seed(preset: str, seed: int, out: Path, data_from: Path | None = None) -> dict:
    """One seed's run; ``data_from``: an earlier seed's run whose rendered data it shares (the data
    do not depend on the seed)."""
    results = out / "results.json"
    if not results.is_file():
        extra = ["--data-from", str(data_from.resolve())] if data_from is not None else []
        subprocess.run([sys.executable, "-m", "experiments.ambiguity", "--preset", preset, "--seed", str(seed),
                        "--out", str(out), *extra], cwd=ROOT, check=True)
    return json.loads(results.read_text())


def table(rows: dict[int, dict]) -> str:
    """One row per figure (they are many), one column per seed, then min / mean / max; the target
    of the full preset where the figure has one."""
    seeds = list(rows)
    lines = ["| figure | target | " + " | ".join(f"seed {s}" for s in seeds) + " | min | mean | max |",
             "|---|---|" + "---|" * (len(seeds) + 3)]
    lines.append("| CPU | | " + " | ".join(rows[s]["cpu_model"] for s in seeds) + " | | | |")
    lines.append("| wall s | | " + " | ".join(f"{rows[s]['wall_s']:.0f}" for s in seeds) + " | | | |")
    names = list(dict.fromkeys(name for s in seeds for name in rows[s]["figures"]))
    for name in names:   # a diffusion-only seed lacks the deterministic ablation's figures: "-"
        values = [rows[s]["figures"].get(name) for s in seeds]
        known = [v for v in values if v is not None]
        target = " ".join(map(str, claims.TARGETS[name])) if name in claims.TARGETS else ""
        lines.append(f"| {name} | {target} | " + " | ".join("-" if v is None else f"{v:.3f}" for v in values)
                     + f" | {min(known):.3f} | {sum(known) / len(known):.3f} | {max(known):.3f} |")
    lines += ["", "Targets missed: " + ("; ".join(f"seed {s}: {', '.join(rows[s]['misses'])}" for s in seeds
                                                 if rows[s]["misses"]) or "none")]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="ci")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    parser.add_argument("--out", type=Path, default=Path("out/ambiguity_seeds"))
    args = parser.parse_args(argv)
    rows = {}
    for seed in args.seeds:
        first = args.out / f"seed_{args.seeds[0]}"
        results = run_seed(args.preset, seed, args.out / f"seed_{seed}", None if seed == args.seeds[0] else first)
        rows[seed] = {"cpu_model": results["machine"]["cpu_model"], "wall_s": results["seconds"]["this_run_total"],
                      "figures": claims.figures(results), "machine": results["machine"]}
        rows[seed]["misses"] = claims.target_misses(rows[seed]["figures"])
    (args.out / "spread.json").write_text(json.dumps(rows, indent=1))
    (args.out / "spread.md").write_text(table(rows))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
