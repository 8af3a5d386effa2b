"""The `dataprep` command: dataprep's own stages (dataprep.cli) plus `demo`, which spans both
packages and so lives above them."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from dataprep import cli as dataprep_cli


def _demo(args) -> int:
    from pipeline.demo import run_demo   # imports torch: only for this command

    result, ok = run_demo(args.out, args.job, args.train_steps)
    for line in result["verify_problems"]:
        print(f"problem: {line}", file=sys.stderr)
    result["verify_problems"] = len(result["verify_problems"])
    print(json.dumps(result, indent=1))
    return 0 if ok else 1


def build_parser():
    """dataprep's parser with `demo` added (docs/cli.md is checked against it)."""
    parser, commands = dataprep_cli.build_parser()
    p = commands.add_parser("demo", help="synth -> render -> verify -> preview -> train on the bundled synthetic data")
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--job", type=Path, default=None, help="TOML job spec (default: render_jobs/train_tiny.toml)")
    p.add_argument("--train-steps", type=int, default=50,
                   help="steps of `model train --config tiny` (then 3 samples of one example); 0 skips both")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "demo" and args.job is None:
        from pipeline.demo import DEMO_JOB
        args.job = DEMO_JOB
    return dataprep_cli.run(args, {"demo": _demo})


if __name__ == "__main__":
    sys.exit(main())
