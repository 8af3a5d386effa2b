"""Run a render job: plan once, render the shards that are not finished on one of three
executors, and write the manifest. All executors call the same ``worker.render_shard`` on the
same plan, so they produce the same dataset.

- local (default): a process pool on this machine; worker processes are recycled after a few
  shards so that memory cannot creep over long jobs (mitsuba3 #1890, #1533).
- Ray: ``ray.init(address)`` on an existing cluster (or a local instance for tests); tasks
  write to ``out`` directly, which must be a filesystem shared by the cluster.
- slices: ``task_index`` / ``num_tasks`` for Slurm job arrays and Kubernetes indexed jobs; each
  slice writes its own manifest, and ``merge_slice_manifests`` joins them.
"""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from dataprep.format import manifest as manifests
from dataprep.jobs.lock import FolderBusy, hold
from dataprep.jobs.pool import Broken, OutputFailed, ShardRun, WorkersCannotStart, init_worker, run_local
from dataprep.render.example import software_versions
from dataprep.render.denoise import check_available
from dataprep.inputs.hdri import hdri_id
from dataprep.inputs.roots import as_roots, common_root, hdris_in_roots, scans_in_roots
from dataprep.inputs.inventory import (HDRI_CHECKS, HdriCheck, Skipped, changed_inputs, check_hdris, hdri_failure,
                                       write_hdri_checks)
from dataprep.jobs.spec import JobSpec
from dataprep.jobs.plan import Plan, make_plan
from dataprep.format.shards import write_json_atomic
from dataprep.jobs.worker import INTERRUPTED, STAGES, OutputError, finished_record, render_shard

JOB_FILE = "job.json"


class RenderError(RuntimeError):
    """A job that cannot run as asked (not a per-scan failure, which is recorded instead)."""


class Interrupted(RuntimeError):
    """SIGINT or SIGTERM stopped the job; what was finished is on disk, a re-run resumes."""

    def __init__(self, signum: int, finished: int, total: int, out: Path):
        self.signum, self.finished, self.total = signum, finished, total
        super().__init__(f"interrupted by {signal.Signals(signum).name}: {finished} of {total} shards are finished "
                         f"and kept in {out}; re-run the same command to resume")


class OutputStopped(RuntimeError):
    """Writing into ``--out`` failed (a full disk, a read-only folder): the job stopped at once."""


@dataclass
class Summary:
    examples: int = 0               # examples in the finished shards of this run's scope
    rendered_shards: int = 0        # shards rendered by this run
    skipped_shards: int = 0         # shards already finished on disk
    failures: list = field(default_factory=list)       # scans that could not be rendered (their examples are missing)
    refused_hdris: list = field(default_factory=list)  # HDRIs left out of the plan (manifest failures, no examples)
    warnings: list = field(default_factory=list)       # {"scan_id", "path", "warning"} of the scope's scans
    skipped_inputs: list = field(default_factory=list)  # {"kind", "path", "reason"}: entries not used
    rerendered_shards: list = field(default_factory=list)  # names, re-rendered for changed inputs
    broken_shards: list = field(default_factory=list)  # shards whose worker died (no record)
    seconds: dict = field(default_factory=lambda: {stage: 0.0 for stage in STAGES})
    wall_seconds: float = 0.0
    manifest: Path | None = None
    worker_memory: int | None = None   # bytes per worker (budget and limit)

    @property
    def ok(self) -> bool:
        return not self.failures and not self.broken_shards


def manifest_header(plan: Plan, scans_root: Path, hdri_root: Path | None, hdri_checks: list[HdriCheck],
                    skipped: list[Skipped], roots: tuple[list[Path], list[Path]] = ((), ())) -> dict:
    """Everything the manifest says besides the shards: job, plan, every input (used, refused as
    ``input_failures``, skipped with its reason), software. With several scan or HDRI folders,
    ``scans_root`` / ``hdri_root`` are their common parent and ``scans_roots`` / ``hdri_roots``
    list them (a one-folder job's manifest has neither list)."""
    sha = {c.path: c.sha256 for c in hdri_checks}
    header = {
        "job": plan.job.to_dict(), "job_fingerprint": plan.job.fingerprint(),
        "plan_fingerprint": plan.fingerprint(),
        "inputs": {"scans_root": str(scans_root), "hdri_root": str(hdri_root) if hdri_root else None,
                   "scans": {s.scan_id: {"mesh": str(s.mesh.relative_to(scans_root)) if s.mesh else None}
                             for s in plan.scans},
                   "hdris": {hdri_id(p): {"file": str(p.relative_to(hdri_root)), "sha256": sha[p]}
                             for p in plan.hdris},
                   "skipped": [asdict(s) for s in skipped]},
        "input_failures": [hdri_failure(c, hdri_root) for c in hdri_checks if c.problem is not None],
        "shard_names": [s.name for s in plan.shards],
        "software": software_versions(),
    }
    for key, given in (("scans_roots", roots[0]), ("hdri_roots", roots[1])):
        if len(given) > 1:
            header["inputs"][key] = [str(r) for r in given]
    return header


def _claim(out: Path, plan: Plan) -> None:
    """Refuse to mix two different plans in one output folder, saying what differs."""
    path = out / JOB_FILE
    mine = {"job": plan.job.to_dict(), "plan_fingerprint": plan.fingerprint(), "shards": len(plan.shards),
            "examples": plan.num_examples, "scans": [s.scan_id for s in plan.scans],
            "hdris": [hdri_id(p) for p in plan.hdris]}
    if path.is_file():
        theirs = json.loads(path.read_text())
        if theirs.get("plan_fingerprint") != mine["plan_fingerprint"]:
            raise RenderError(f"{out} holds another plan's dataset (plan {theirs.get('plan_fingerprint', '?')[:12]}, "
                              f"this one is {mine['plan_fingerprint'][:12]}): {_plan_difference(theirs, mine)}; "
                              "use a new --out")
        return
    write_json_atomic(path, mine)


def _changed_keys(old: dict, new: dict) -> list[str]:
    keys = []
    for section in sorted({*old, *new}):
        a, b = old.get(section), new.get(section)
        if isinstance(a, dict) and isinstance(b, dict):
            keys += [f"{section}.{key}" for key in sorted({*a, *b}) if a.get(key) != b.get(key)]
        elif a != b:
            keys.append(section)
    return keys


def _plan_difference(theirs: dict, mine: dict) -> str:
    mine = json.loads(json.dumps(mine))   # compared as JSON values: job.json holds lists where the job has tuples
    if theirs.get("job") != mine["job"]:
        return f"the job differs ({', '.join(_changed_keys(theirs.get('job', {}), mine['job']))})"
    parts = []
    for kind in ("scans", "hdris"):
        if kind not in theirs:
            return "same job; that folder was planned by an older dataprep, or its inputs differ"
        added, removed = sorted(set(mine[kind]) - set(theirs[kind])), sorted(set(theirs[kind]) - set(mine[kind]))
        for word, ids in (("added", added), ("gone", removed)):
            if ids:
                parts.append(f"{kind} {word}: {', '.join(ids[:5])}{' ...' if len(ids) > 5 else ''} ({len(ids)})")
    # A refused HDRI or scan is "gone" here: it is in the manifest's failures, not in the plan.
    return "; ".join(parts) or "same job and inputs, different planning rules (another dataprep version)"


def run_job(job: JobSpec, scans_root: Path | list[Path], hdri_root: Path | list[Path] | None, out: Path, *,
            workers: int = 1, recycle_after_scans: int = 16, ray_address: str | None = None,
            task_index: int | None = None, num_tasks: int | None = None, progress: bool = True,
            rerender_changed: bool = False, worker_memory: int | None = None, bare_ids: bool = False) -> Summary:
    """Render every unfinished shard of the plan (or of one slice) and write the manifest.

    ``scans_root`` / ``hdri_root``: one folder, or several (dataprep.inputs.roots: ids, paths and
    ``bare_ids``).

    ``worker_memory``: bytes each worker may use (default ``budget.default_worker_memory``): a scan
    whose estimate exceeds it fails before decoding, and local workers are held to it
    (RLIMIT_DATA), so an estimate that was wrong ends in that scan's failure, not a dead job.
    Raises Interrupted (SIGINT, SIGTERM), OutputStopped (writing into ``out`` failed), RenderError."""
    from dataprep.format.sizes import format_bytes
    from dataprep.inputs.budget import default_worker_memory
    start = time.perf_counter()
    scan_roots, hdri_roots = as_roots(scans_root), as_roots(hdri_root)
    scans_root = common_root(scan_roots)
    hdri_root = common_root(hdri_roots) if hdri_roots else None
    out = Path(out)
    budget = worker_memory or default_worker_memory(max(1, workers))
    from dataprep.variant import mitsuba
    mitsuba()  # an unusable variant is refused here, before any shard is planned or recorded
    try:
        check_available(job.render.denoise)  # likewise a denoiser this machine does not have
    except ValueError as error:
        raise RenderError(str(error)) from error
    if job.shard_memory_estimate() > budget:   # likewise a job whose every shard would exhaust a worker
        raise RenderError(f"one shard of this job needs an estimated {format_bytes(job.shard_memory_estimate())} "
                          f"(image resolution, views and points per shard), over the worker memory budget of "
                          f"{format_bytes(budget)} (--worker-memory); lower [output] examples_per_shard or "
                          "[points] counts, or give each worker more memory")
    sources_found, skipped = scans_in_roots(scan_roots, bare_ids)
    checks = []
    if hdri_root:
        candidates, skipped_hdris = hdris_in_roots(hdri_roots)
        skipped += skipped_hdris
        if not candidates:
            raise RenderError(f"{hdri_root}: no .exr or .hdr files (leave out --hdri for a uniform white environment)")
        checks = check_hdris(candidates, out / HDRI_CHECKS, memory_budget=budget)
        if all(c.problem is not None for c in checks):
            first = checks[0]
            raise RenderError(f"{hdri_root}: no usable HDRI: all {len(checks)} refused "
                              f"(e.g. {first.key(hdri_root)}: {first.problem})")
    plan = make_plan(job, sources_found, [c.path for c in checks if c.problem is None])
    if not plan.shards:
        raise RenderError(f"{scans_root}: no scans found" + (f" ({len(skipped)} entries skipped, e.g. "
                                                             f"{skipped[0].path}: {skipped[0].reason})" if skipped else ""))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OutputStopped(f"cannot create {out}: {error.strerror or error}") from error
    try:
        with hold(out, task_index, num_tasks):
            summary = _render_plan(plan, checks, skipped, scans_root, hdri_root, out, workers=workers,
                                   recycle_after_scans=recycle_after_scans, ray_address=ray_address,
                                   task_index=task_index, num_tasks=num_tasks, progress=progress,
                                   rerender_changed=rerender_changed, budget=budget,
                                   roots=(scan_roots, hdri_roots))
    except FolderBusy as error:
        raise RenderError(str(error)) from error
    except OSError as error:         # the job's own files in `out` (job.json, hdri_checks.json, manifest)
        raise OutputStopped(f"{error.filename or out}: {error.strerror or error}") from error
    summary.wall_seconds = time.perf_counter() - start
    return summary


def _render_plan(plan: Plan, checks, skipped, scans_root: Path, hdri_root: Path | None, out: Path, *, workers,
                 recycle_after_scans, ray_address, task_index, num_tasks, progress, rerender_changed,
                 budget: int, roots: tuple[list[Path], list[Path]] = ((), ())) -> Summary:
    job = plan.job
    _claim(out, plan)
    if checks:
        write_hdri_checks(checks, out / HDRI_CHECKS)
    fingerprint = plan.fingerprint()
    scope = plan.shards if task_index is None else plan.slice(task_index, num_tasks)
    summary = Summary(skipped_inputs=[asdict(s) for s in skipped], worker_memory=budget)
    sources = {s.scan_id: s for s in plan.scans}
    hdri_paths = {hdri_id(p): p for p in plan.hdris}
    records, todo, changed = [], [], {}
    for shard in scope:
        record = finished_record(out, shard, fingerprint)
        if record is not None:
            changes = changed_inputs(record, sources, scans_root, hdri_paths, hdri_root)
            if changes:
                changed[shard.name] = changes
                if rerender_changed:
                    record = None
        if record is None:
            todo.append(shard)
        else:
            records.append(record)
    if changed and not rerender_changed:
        raise RenderError(_changed_message(changed))
    summary.rerendered_shards = sorted(changed)
    summary.skipped_shards = len(records)

    def args(shard):
        """What a worker needs for one shard: only its own scans and HDRIs travel with it."""
        return ({s: sources[s] for s in shard.scan_ids},
                {h: hdri_paths[h] for h in {t.hdri_id for t in shard.examples} - {None}},
                scans_root, hdri_root, out, fingerprint, budget)

    bar = tqdm(total=sum(len(s.examples) for s in scope), initial=sum(r["count"] for r in records),
               unit="ex", desc=f"render {out.name}", disable=not progress, smoothing=0.1)
    try:
        with _signals_stop_the_job():
            for shard, result in _execute(job, todo, args, workers, recycle_after_scans, ray_address, budget):
                if isinstance(result, (Broken, BaseException)):
                    reason = result.reason if isinstance(result, Broken) else f"{type(result).__name__}: {result}"
                    summary.broken_shards.append({"shard": shard.name, "reason": reason})
                    continue
                records.append(result)
                summary.rendered_shards += 1
                for stage, seconds in result["seconds"].items():
                    summary.seconds[stage] += seconds
                bar.update(len(shard.examples))
    except _Stop as stop:
        raise Interrupted(stop.signum, len(records), len(scope), out) from None
    except WorkersCannotStart as error:
        raise RenderError(f"{error}: see the worker's messages above; nothing was recorded for the unfinished shards") from None
    except (OutputFailed, OutputError) as error:
        raise OutputStopped(f"{error}; the job stopped at once: {len(records)} of {len(scope)} shards are "
                            f"finished and kept in {out}; fix that, then re-run the same command to resume") from None
    finally:
        bar.close()
    summary.examples = sum(r["count"] for r in records)
    header = manifest_header(plan, scans_root, hdri_root, checks, skipped, roots)
    summary.failures = [f for r in records for f in r["failures"]]
    summary.refused_hdris = header["input_failures"]
    summary.warnings = [w for r in records for w in r.get("warnings", [])]
    if not summary.broken_shards:
        if task_index is None:
            summary.manifest = manifests.write_manifest(out, manifests.build_manifest(header, records))
        else:
            data = {"header": header, "slice": {"task_index": task_index, "num_tasks": num_tasks},
                    "records": sorted(records, key=lambda r: r["index"])}
            summary.manifest = out / manifests.slice_manifest_name(task_index, num_tasks)
            write_json_atomic(summary.manifest, data)
    return summary


class _Stop(BaseException):
    """Raised in the main thread by SIGINT or SIGTERM while shards render."""

    def __init__(self, signum: int):
        self.signum = signum


class _signals_stop_the_job:
    """SIGINT and SIGTERM raise _Stop in the main thread while the job renders: the pool kills its
    workers (they ignore both signals) and what is finished stays on disk. In the in-process
    executor (--workers 0) INTERRUPTED tells render_shard that the error Mitsuba raised on the way
    out is the interruption, not the example's failure."""

    def __enter__(self):
        self.previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self.previous[signum] = signal.signal(signum, self._handler)
        INTERRUPTED.clear()
        return self

    def _handler(self, signum, frame):
        INTERRUPTED.set()
        raise _Stop(signum)

    def __exit__(self, kind, value, tb):
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
        if kind is KeyboardInterrupt:          # raised by render_shard after INTERRUPTED was set
            raise _Stop(signal.SIGINT) from None
        INTERRUPTED.clear()
        return False


def _changed_message(changed: dict[str, list[tuple[str, str]]]) -> str:
    files = {}
    for shard, changes in sorted(changed.items()):
        for name, why in changes:
            files.setdefault((name, why), []).append(shard)
    lines = [f"  {name} ({why}): in {', '.join(shards[:3])}{' ...' if len(shards) > 3 else ''}"
             for (name, why), shards in sorted(files.items())[:20]]
    more = f"\n  ... and {len(files) - 20} more" if len(files) > 20 else ""
    return (f"{len(files)} input files changed since the {len(changed)} shards that hold them were rendered:\n"
            + "\n".join(lines) + more + "\nre-render exactly those shards with --rerender-changed, or restore the files")


def _execute(job: JobSpec, shards, args, workers: int, recycle_after_scans: int, ray_address: str | None,
             budget: int):
    """Yield (shard, record, Broken or exception) as shards finish, on the chosen executor."""
    if not shards:
        return
    if ray_address is not None:
        yield from _execute_ray(job, shards, args, ray_address, recycle_after_scans)
        return
    if workers <= 0:  # in this process: for debugging and profiling (no memory limit is set)
        for shard in shards:
            yield shard, render_shard(job, shard, *args(shard))
        return
    cores = os.cpu_count() or 1
    per_child = max(1, recycle_after_scans // job.scans_per_shard)
    runs = [ShardRun(shard, args(shard)) for shard in shards]
    yield from run_local(job, runs, workers, per_child, max(1, cores // workers), budget)


def _execute_ray(job: JobSpec, shards, args, address: str, recycle_after_scans: int):
    try:
        import ray
    except ImportError as error:
        raise RenderError("--ray needs the ray package: pip install 'ray>=2.50'") from error
    if not ray.is_initialized():
        try:
            if address == "local":
                ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        except ConnectionError as error:
            raise RenderError(f"cannot connect to a Ray cluster at {address!r}: {error}") from error
    remote = ray.remote(max_calls=max(1, recycle_after_scans // job.scans_per_shard))(_ray_shard)
    pending = {remote.remote(job, shard, *args(shard)): shard for shard in shards}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        shard = pending.pop(done[0])
        try:
            yield shard, ray.get(done[0])
        except Exception as error:  # noqa: BLE001
            yield shard, error


def _ray_shard(job, shard, *args):
    # One Ray task per CPU (Ray's default num_cpus=1): Dr.Jit must not use every core of the node.
    init_worker(threads=1)
    return render_shard(job, shard, *args)
