"""`dataprep` command line. Thin: parses arguments and calls library functions.

    dataprep synth --out data/synth               # a synthetic person + HDRI
    dataprep view --scan data/synth/scans/synth_person --hdri data/synth/hdri/synth_sky.exr --out out/v
    dataprep demo --out out/demo                  # end to end, synth -> ... -> sample (pipeline.cli adds it)
    dataprep render --scans DIR --hdri DIR [--job render_jobs/default.toml] [--out out/render]
    dataprep merge-manifests out/render            # after all slices of a batch array finished
    dataprep verify out/render                     # manifest vs shards, format and value checks
    dataprep preview out/render --out preview.png  # contact sheet of the first examples
    dataprep report out/render --out report.html   # one HTML page: inputs, counts, histograms, thumbnails
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dataprep.inputs.scan import ScanError
from dataprep.render.samplers import SAMPLERS
from dataprep.jobs.execute import Interrupted, OutputStopped, RenderError
from dataprep.format.exr import ExrError
from dataprep.format.shards import ShardError
from dataprep.jobs.spec import JobError
from dataprep.variant import VariantError
from dataprep.render import band
from dataprep.render.denoise import DENOISERS, QUALITIES, DenoiseSettings, check_available, check_request, check_resolution
from dataprep.render.views import ViewSettings, render_scan_file


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, not {value}")
    return value


def _gibibytes(text: str) -> int:
    value = float(text)
    if not 0.1 <= value <= 1 << 20:
        raise argparse.ArgumentTypeError(f"must be a size in GiB of at least 0.1, not {text}")
    return int(value * (1 << 30))


def _open_interval(lo: float, hi: float):
    def parse(text: str) -> float:
        value = float(text)
        if not lo < value < hi:
            raise argparse.ArgumentTypeError(f"must lie strictly between {lo:g} and {hi:g}, not {value:g}")
        return value
    return parse


def _add_view_settings(p: argparse.ArgumentParser) -> None:
    d = ViewSettings()
    p.add_argument("--resolution", type=_positive_int, default=d.resolution, help="square image size in pixels")
    p.add_argument("--camera", choices=("perspective", "orthographic"), default=d.camera)
    p.add_argument("--fov", type=_open_interval(0, 180), default=d.fov_deg,
                   help="horizontal field of view, degrees")
    p.add_argument("--pitch", type=_open_interval(-90, 90), default=d.pitch_deg, help="camera elevation, degrees")
    p.add_argument("--spp", type=_positive_int, default=d.spp, help="samples per pixel of the shaded RGB")
    p.add_argument("--sampler", choices=SAMPLERS, default=d.sampler,
                   help="Mitsuba sampler of the shaded RGB (multijitter needs a full grid of samples: docs/jobs.md)")
    p.add_argument("--denoise", choices=DENOISERS, default=d.denoise,
                   help="denoise the shaded RGB with Open Image Denoise, the front albedo and normals as guides")
    p.add_argument("--denoise-quality", choices=QUALITIES, default=None,
                   help=f"with --denoise oidn: OIDN filter quality (default {DenoiseSettings.quality})")
    p.add_argument("--keep-noisy", action="store_true", help="with --denoise oidn: also write the raw RGB (layer rgb_noisy)")
    p.add_argument("--band-width", type=_non_negative_int, default=d.band_width,
                   help="with --band-spp: pixels from the silhouette that get the extra samples (docs/format.md)")
    p.add_argument("--band-spp", type=_non_negative_int, default=d.band_spp,
                   help="extra samples per pixel of the silhouette band, after the geometry maps")
    p.add_argument("--band-denoised", action="store_true",
                   help="with --band-spp and --denoise oidn: the band takes the denoiser's output (default: its raw samples)")
    p.add_argument("--seed", type=int, default=d.seed, help="base seed; view k uses seed + k")
    p.add_argument("--max-faces", type=_positive_int, default=None, help="decimate the scan to this many faces")
    p.add_argument("--views", type=_positive_int, default=4, help="number of views, evenly spaced in yaw from 0")


def _settings(args) -> ViewSettings:
    if args.denoise == "none" and args.denoise_quality is not None:
        raise ValueError("--denoise-quality needs --denoise oidn")
    quality = args.denoise_quality or DenoiseSettings.quality
    check_request(args.denoise, quality, args.keep_noisy)
    check_resolution(args.denoise, args.resolution)
    check_available(args.denoise)
    band.check_request(args.band_width, args.band_spp, args.sampler, args.band_denoised, args.denoise)
    return ViewSettings(resolution=args.resolution, camera=args.camera, fov_deg=args.fov,
                        pitch_deg=args.pitch, spp=args.spp, sampler=args.sampler, seed=args.seed,
                        max_faces=args.max_faces, denoise=args.denoise, denoise_quality=quality,
                        keep_noisy=args.keep_noisy, band_width=args.band_width, band_spp=args.band_spp,
                        band_denoised=args.band_denoised)


def _yaws(n: int) -> list[float]:
    return [360.0 * k / n for k in range(n)]


def _report(out: Path, timings, n: int) -> None:
    per_call = {k: round(v, 4) for k, v in timings.per_call().items()}
    print(json.dumps({"out": str(out), "views": n, "seconds_per_call": per_call}, indent=1))


SHOWN = 20  # skipped inputs listed one by one; the rest are counted (all are in the manifest)


def _render(args) -> int:
    from dataprep.jobs.execute import run_job
    from dataprep.jobs.spec import JobSpec, load_job

    if (args.task_index is None) != (args.num_tasks is None):
        raise RenderError("--task-index and --num-tasks go together")
    if args.task_index is not None and not 0 <= args.task_index < args.num_tasks:
        raise RenderError(f"--task-index {args.task_index} is not in [0, {args.num_tasks})")
    job = load_job(args.job) if args.job else JobSpec()
    summary = run_job(job, args.scans, args.hdri, args.out, workers=args.workers, bare_ids=args.bare_ids,
                      recycle_after_scans=args.recycle_after_scans, ray_address=args.ray,
                      task_index=args.task_index, num_tasks=args.num_tasks, progress=not args.no_progress,
                      rerender_changed=args.rerender_changed, worker_memory=args.worker_memory)
    print(json.dumps({
        "out": str(args.out), "manifest": str(summary.manifest) if summary.manifest else None,
        "examples": summary.examples, "rendered_shards": summary.rendered_shards,
        "skipped_shards": summary.skipped_shards, "failures": len(summary.failures),
        "warnings": len(summary.warnings), "refused_hdris": len(summary.refused_hdris),
        "skipped_inputs": len(summary.skipped_inputs), "rerendered_shards": summary.rerendered_shards,
        "broken_shards": summary.broken_shards, "wall_seconds": round(summary.wall_seconds, 2),
        "seconds_per_stage": {k: round(v, 2) for k, v in summary.seconds.items()}}, indent=1))
    for skip in summary.skipped_inputs[:SHOWN]:
        print(f"dataprep: skipped {skip['kind']} {skip['path']}: {skip['reason']}", file=sys.stderr)
    if len(summary.skipped_inputs) > SHOWN:
        print(f"dataprep: ... {len(summary.skipped_inputs) - SHOWN} more skipped (manifest.json: inputs.skipped)",
              file=sys.stderr)
    for refused in summary.refused_hdris:
        print(f"dataprep: warning: HDRI {refused['path']} left out: {refused['reason']}", file=sys.stderr)
    for warning in summary.warnings:
        print(f"dataprep: {warning['path']}: {warning['warning']}", file=sys.stderr)
    for failure in summary.failures:
        print(f"dataprep: failed: {failure['path']}: {failure['reason']} ({len(failure['examples'])} examples)",
              file=sys.stderr)
    if not summary.ok:
        hint = []
        if summary.broken_shards:
            hint.append("re-run the same command to retry the broken shards")
        if summary.failures:
            hint.append("failures are final for this plan: fix the input, then delete the shards that "
                        "hold it (records/ names them) and re-run")
        print(f"dataprep: {len(summary.failures)} failures, {len(summary.broken_shards)} broken shards "
              f"({'; '.join(hint)})", file=sys.stderr)
        return 1
    return 0


def _dataset_report(args) -> int:
    from dataprep.checks.report import write_report
    stats = write_report(args.out_dir, args.out, max_decoded=args.max_decoded, thumbnails=args.thumbnails)
    print(f"wrote {args.out} ({stats.examples} examples, {len(stats.decoded)} decoded, "
          f"{len(stats.problems)} unreadable)")
    return 0


def build_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """The parser of every dataprep stage, and its subcommands (pipeline.cli adds ``demo``)."""
    parser = argparse.ArgumentParser(prog="dataprep", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)

    p = commands.add_parser("synth", help="write the procedural synthetic person and HDRI")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ambiguous", action="store_true",
                   help="four people identical from the front, with plain/backpack x blue/red backs")

    p = commands.add_parser("view", help="render views of one scan under one HDRI into a folder")
    p.add_argument("--scan", type=Path, required=True, help="scan folder or mesh file")
    p.add_argument("--hdri", type=Path, default=None, help=".exr or .hdr; default: uniform white")
    p.add_argument("--out", type=Path, required=True)
    _add_view_settings(p)

    p = commands.add_parser("render", help="render a dataset of WebDataset EXR shards from a job spec")
    p.add_argument("--scans", type=Path, action="append", required=True,
                   help="folder of scans (one subfolder or mesh each); repeat for several collections "
                        "(ids are then prefixed with the folder's name)")
    p.add_argument("--hdri", type=Path, action="append", default=None,
                   help="folder of .exr/.hdr maps (repeatable); default: uniform white")
    p.add_argument("--bare-ids", action="store_true",
                   help="with several --scans: keep each folder's own scan ids (an id in two folders is refused)")
    p.add_argument("--job", type=Path, default=None, help="TOML job spec; default: built-in (= render_jobs/default.toml)")
    p.add_argument("--out", type=Path, default=Path("out/render"))
    p.add_argument("--workers", type=int, default=1,
                   help="local worker processes (each gets cores/workers Dr.Jit threads); 0 = in this process")
    p.add_argument("--worker-memory", type=_gibibytes, default=None, metavar="GIB",
                   help="memory each worker may use, GiB: a scan estimated (from its files' headers) to need more "
                        "fails before it is decoded, and workers are held to it; default: this machine's (or cgroup's) "
                        "memory less 1/8 of it (0.5-2 GiB) for the job itself, shared by the workers (docs/cli.md)")
    p.add_argument("--recycle-after-scans", type=_positive_int, default=16,
                   help="replace a worker process after this many scans (bounds memory creep)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run on Ray: 'auto' (existing cluster), host:port, or 'local' (start one here)")
    p.add_argument("--task-index", type=int, default=None, help="this slice of a batch array (0-based)")
    p.add_argument("--num-tasks", type=_positive_int, default=None, help="number of slices of the batch array")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--rerender-changed", action="store_true",
                   help="re-render the finished shards whose inputs (scan files, HDRIs) changed since; "
                        "without it a resume refuses them, naming the files")

    p = commands.add_parser("merge-manifests", help="join the slice manifests of a batch-array job")
    p.add_argument("out", type=Path)

    p = commands.add_parser("verify", help="check a dataset folder against its manifest and the format")
    p.add_argument("out", type=Path, help="dataset folder (with manifest.json)")
    p.add_argument("--quiet", action="store_true", help="only the summary line and the exit code")

    p = commands.add_parser("preview", help="contact sheet PNG of the first examples of a shard or dataset")
    p.add_argument("source", type=Path, help="a shard .tar or a dataset folder")
    p.add_argument("--out", type=Path, required=True, help="PNG file to write")
    p.add_argument("--max-examples", type=_positive_int, default=4)

    p = commands.add_parser("report", help="one self-contained HTML page about a dataset (docs/cli.md)")
    p.add_argument("out_dir", type=Path, metavar="DIR", help="dataset folder (with manifest.json)")
    p.add_argument("--out", type=Path, required=True, help="HTML file to write")
    p.add_argument("--max-decoded", type=_positive_int, default=2000,
                   help="decode the EXRs of at most this many examples, evenly spaced (mask and depth statistics)")
    p.add_argument("--thumbnails", type=int, default=24, help="thumbnails shown, among the decoded examples")
    return parser, commands


def main(argv: list[str] | None = None) -> int:
    return run(build_parser()[0].parse_args(argv))


def run(args, commands: dict | None = None) -> int:
    """Run one parsed command, its errors as messages and exit codes. ``commands``: more commands
    by name (a function of args -> exit code), the ones that sit above dataprep (pipeline.cli)."""
    try:
        if commands and args.command in commands:
            return commands[args.command](args)
        elif args.command == "synth":
            from dataprep.synth.procedural import write_synth_inputs
            scans, hdris = write_synth_inputs(args.out, seed=args.seed, ambiguous=args.ambiguous)
            print(f"wrote {scans} and {hdris}")
        elif args.command == "view":
            timings = render_scan_file(args.scan, args.hdri, args.out, _yaws(args.views), _settings(args))
            _report(args.out, timings, args.views)
        elif args.command == "render":
            return _render(args)
        elif args.command == "verify":
            from dataprep.checks.verify import verify_dataset
            report = verify_dataset(args.out)
            if not args.quiet:
                for line in report.problems:
                    print(f"problem: {line}")
                for line in report.warnings:
                    print(f"warning: {line}")
            print(f"{args.out}: {report.shards} shards, {report.examples} examples, "
                  f"{len(report.problems)} problems, {len(report.warnings)} warnings")
            return 0 if report.ok else 1
        elif args.command == "preview":
            from dataprep.checks.shard_preview import write_dataset_preview
            keys = write_dataset_preview(args.source, args.out, args.max_examples)
            print(f"wrote {args.out} ({len(keys)} examples: {', '.join(keys)})")
        elif args.command == "report":
            return _dataset_report(args)
        elif args.command == "merge-manifests":
            from dataprep.format.manifest import merge_slice_manifests
            print(f"wrote {merge_slice_manifests(args.out)}")
    except Interrupted as error:
        print(f"dataprep: {error}", file=sys.stderr)
        return 128 + error.signum
    except KeyboardInterrupt:      # outside rendering (inventory, HDRI checks, planning; other commands)
        print("dataprep: interrupted by SIGINT", file=sys.stderr)
        return 130
    except (ScanError, VariantError, JobError, RenderError, OutputStopped, ShardError, ExrError, ValueError) as error:
        print(f"dataprep: {error}", file=sys.stderr)
        return 2
    except OSError as error:       # the command's own paths: --out not writable, a missing --job, ...
        print(f"dataprep: {error.filename or ''}{': ' if error.filename else ''}{error.strerror or error}",
              file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
