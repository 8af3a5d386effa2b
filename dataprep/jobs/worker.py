"""Render one shard: every example of its scans, written as one atomic tar plus a record.

Runs inside an executor's worker process (local pool, Ray task or one slice of a batch array);
everything it needs arrives as arguments, and everything it produces is on disk under ``out``.
The scene of a scan is built once and reused for all of its views (and HDRIs are swapped in
place), so scene load and kernel compilation are paid once per scan, not per view.
"""
from __future__ import annotations

import collections
import concurrent.futures
import json
import resource
import threading
import traceback
from dataclasses import asdict
from pathlib import Path

from dataprep.format import shards
from dataprep.render.cameras import framed_camera
from dataprep.inputs.clean import WARNING
from dataprep.render.example import Lighting, Provenance, relative_path, render_example
from dataprep.format.exr import encode_example, exr_threads
from dataprep.inputs.hdri import Environment, load_environment
from dataprep.inputs.inventory import file_record, scan_file_records
from dataprep.jobs.spec import JobSpec
from dataprep.inputs.normals import shading_normals
from dataprep.jobs.plan import ExampleTask, ShardTask
from dataprep.render.points import PointSampler
from dataprep.inputs.scan import ScanError
from dataprep.inputs.prepare import prepare_scan
from dataprep.inputs.scans import ScanSource
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.render.timing import Timings
from dataprep.variant import render_threads

RECORDS_DIR = "records"
STAGES = {"load": ("load",), "rgb": ("shaded_rgb", "band", "denoise"), "geometry": ("geometry_maps",),
          "points": ("points",), "write": ("encode", "write")}


class OutputError(RuntimeError):
    """Writing into the output folder failed (no space, read-only, I/O error): the job stops, since
    every later shard would fail the same way after being rendered."""


# Set by the in-process executor's signal handler (--workers 0): a KeyboardInterrupt raised inside
# Mitsuba reaches Python wrapped in a RuntimeError, which must not be recorded as the example's failure.
INTERRUPTED = threading.Event()


def _stop_if_interrupted() -> None:
    if INTERRUPTED.is_set():
        raise KeyboardInterrupt


def record_path(out: Path, shard_name: str) -> Path:
    return Path(out) / RECORDS_DIR / (shard_name.removesuffix(".tar") + ".json")


def finished_record(out: Path, shard: ShardTask, plan_fingerprint: str) -> dict | None:
    """The record of a shard that is complete on disk for this plan, else None."""
    path = record_path(out, shard.name)
    tar = Path(out) / shard.name
    if not (path.is_file() and tar.is_file()):
        return None
    try:
        record = json.loads(path.read_text())
    except ValueError:
        return None
    if record.get("plan_fingerprint") != plan_fingerprint or record.get("bytes") != tar.stat().st_size:
        return None
    return record


def _failure(source: ScanSource | None, path, error: BaseException, keys) -> dict:
    reason = error.reason if isinstance(error, ScanError) else f"{type(error).__name__}: {error}"
    if isinstance(error, MemoryError):
        reason = f"out of memory under the worker memory limit (--worker-memory): {reason}"
    return {"scan_id": source.scan_id if source else None, "path": str(path), "reason": reason,
            "examples": list(keys),
            "traceback": "".join(traceback.format_exception(type(error), error, error.__traceback__))}


class _HdriCache:
    """HDRIs loaded for a shard, the most recently used kept up to ``max_bytes`` of radiance (a shard
    of paper_512 draws ~180 of 500 maps: kept all, 4k maps would hold 18 GB); a broken one fails
    only the examples that use it (its error is remembered, it costs no memory)."""

    def __init__(self, hdris: dict[str, Path], max_bytes: int):
        self.paths, self.max_bytes = hdris, max_bytes
        self.loaded: collections.OrderedDict[str, Environment | ScanError] = collections.OrderedDict()

    def get(self, hdri_id: str | None) -> Environment | None:
        if hdri_id is None:
            return None
        if hdri_id not in self.loaded:
            try:
                self.loaded[hdri_id] = load_environment(self.paths[hdri_id])
            except ScanError as error:
                self.loaded[hdri_id] = error
        self.loaded.move_to_end(hdri_id)
        while sum(v.radiance.nbytes for v in self.loaded.values() if isinstance(v, Environment)) > self.max_bytes:
            oldest = next(k for k, v in self.loaded.items() if isinstance(v, Environment))
            if oldest == hdri_id:
                break                       # the one in use always stays
            del self.loaded[oldest]
        value = self.loaded[hdri_id]
        if isinstance(value, ScanError):
            raise value
        return value


# HDRI radiance a shard keeps loaded, as a share of the worker's memory budget (the rest is the
# scan's, and the renderer's own copy of the map in use).
HDRI_CACHE_SHARE = 0.25
HDRI_CACHE_DEFAULT = 1 << 30      # without a budget (--workers 0 through the API)


def _camera(job: JobSpec, centre, radius: float, task: ExampleTask):
    return framed_camera(job.camera.model, job.image.resolution, centre, radius, yaw_deg=task.yaw_deg,
                         pitch_deg=task.pitch_deg, roll_deg=task.roll_deg, fov_deg=task.fov_deg,
                         margin=job.camera.margin)


# Examples rendered but not yet sampled and encoded: each holds its layers (~20 MB at 512x512),
# so this bounds the memory the overlap costs while keeping the finishing thread busy.
MAX_UNFINISHED = 2


def render_shard(job: JobSpec, shard: ShardTask, sources: dict[str, ScanSource], hdris: dict[str, Path],
                 scans_root: Path, hdri_root: Path | None, out: Path, plan_fingerprint: str,
                 memory_budget: int | None = None, *, progress=None, failed: dict[str, str] | None = None) -> dict:
    """Render, write and record one shard; returns its record (also written to records/).

    ``memory_budget`` (bytes): a scan whose estimated need (``budget.check_scan``, from its files'
    headers) exceeds it fails before it is decoded. ``progress(scan_id, view_index, estimate)`` is
    called before each scan's load and each view (the pool's worker tells its parent, so that a
    death can be charged to its scan). ``failed``: scans already known to kill a worker (scan id ->
    reason), recorded as failures without being loaded. Writing errors raise ``OutputError``.

    Rendering (Mitsuba: geometry maps and the shaded RGB) runs on this thread; each rendered
    example's point samples and encoding (numpy, libigl, zlib, OpenEXR: all release the GIL) run
    on one finishing thread meanwhile, so that on a CPU they fill the render's serial gaps and on
    a GPU they overlap it entirely (docs/performance.md). Results do not depend on the overlap:
    every example is a pure function of its task, and examples and failures are collected in task
    order.
    """
    out = Path(out)
    failed = failed or {}
    try:
        (out / RECORDS_DIR).mkdir(parents=True, exist_ok=True)
        shards.remove_partials(out, shard.name)
    except OSError as error:
        raise OutputError(_output_problem(error, out)) from error
    timings, members, failures, checksums, warnings = Timings(), {}, [], {}, []
    cache = _HdriCache(hdris, int(memory_budget * HDRI_CACHE_SHARE) if memory_budget else HDRI_CACHE_DEFAULT)
    job_fingerprint = job.fingerprint()
    unfinished = collections.deque()  # (task, source, Future) in task order

    def collect(keep: int) -> None:
        while len(unfinished) > keep:
            task, source, future = unfinished.popleft()
            try:
                members[task.key] = future.result()
            except Exception as error:  # noqa: BLE001
                _stop_if_interrupted()
                where = error.path if isinstance(error, ScanError) else source.mesh  # the HDRI or the scan
                failures.append(_failure(source, where, error, [task.key]))

    with exr_threads(render_threads()), \
            concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="finish") as finisher:
        for scan_id in shard.scan_ids:
            source = sources[scan_id]
            tasks = [t for t in shard.examples if t.scan_id == scan_id]
            # One scan's work at a time (its last examples' points included): a worker that dies
            # is then always inside the scan it last reported.
            collect(0)
            try:
                # Recorded for every scan, failed ones too: a resume notices a changed (or fixed) file.
                checksums[scan_id] = scan_file_records(source, Path(scans_root))
                if scan_id in failed:
                    raise ScanError(source.mesh or source.folder, failed[scan_id])
                estimate = _check_budget(source, job, memory_budget,
                                         sorted({hdris[t.hdri_id] for t in tasks if t.hdri_id is not None}))
                if progress is not None:
                    progress(scan_id, None, estimate)
                scan = timings.measure("load", _prepare, job, source)
                warnings += [{"scan_id": scan_id, "path": relative_path(scan.source, scans_root), "warning": note}
                             for note in scan.notes if note.startswith(WARNING)]
                # Once per scan, for the scene and every view's points alike.
                normals = timings.measure("load", shading_normals, scan.vertices, scan.faces)
            except Exception as error:  # noqa: BLE001 - any failure of one scan is recorded, not fatal
                _stop_if_interrupted()
                collect(0)  # keeps failures in task order
                # The file at fault: the mesh, or the texture, MTL or sidecar the ScanError names.
                where = error.path if isinstance(error, ScanError) else source.mesh or source.folder
                failures.append(_failure(source, where, error, [t.key for t in tasks]))
                continue
            centre, radius = bounding_sphere(scan.vertices)
            sampler = finisher.submit(timings.measure, "points", PointSampler, scan, normals)
            scene = None
            for task in tasks:
                if progress is not None:
                    progress(scan_id, task.view_index, estimate)
                try:
                    environment = cache.get(task.hdri_id)
                    camera = _camera(job, centre, radius, task)
                    if scene is None:
                        scene = timings.measure("load", build_scene, scan, camera, environment,
                                                max_depth=job.render.max_depth, sampler=job.render.sampler,
                                                constant_radiance=None if environment else 1.0, normals=normals)
                    if environment is not None:
                        scene.set_environment_map(environment)
                    provenance = Provenance(seed=task.seed, view=asdict(task), job_fingerprint=job_fingerprint,
                                            scans_root=scans_root, hdri_root=hdri_root)
                    layers, meta = render_example(scene, scan, environment, camera,
                                                  Lighting(task.rotation_deg, task.ev), spp=job.render.spp,
                                                  seed=task.seed & 0xFFFFFFFF, example_id=task.key, timings=timings,
                                                  denoise=job.render.denoise_settings, band=job.render.band_settings,
                                                  provenance=provenance)
                    future = finisher.submit(_finish, sampler, camera, task.seed, layers, meta, job, timings)
                except Exception as error:  # noqa: BLE001
                    _stop_if_interrupted()
                    future = concurrent.futures.Future()
                    future.set_exception(error)
                unfinished.append((task, source, future))
                collect(MAX_UNFINISHED)
        collect(0)
    if progress is not None:
        progress(None, None, None)
    tar = out / shard.name
    try:
        sha, size = timings.measure("write", shards.write_shard, tar, members)
    except OSError as error:
        raise OutputError(_output_problem(error, tar)) from error
    except Exception as error:  # noqa: BLE001 - members the tar format refuses cost their scans, not the job
        reason = RuntimeError(f"cannot write shard {shard.name}: {type(error).__name__}: {error}")
        scan_of = {t.key: t.scan_id for t in shard.examples}
        lost = collections.defaultdict(list)
        for key in sorted(members):
            lost[scan_of[key]].append(key)
        failures += [_failure(sources[s], sources[s].mesh or sources[s].folder, reason, keys) for s, keys in lost.items()]
        members = {}
        sha, size = shards.write_shard(tar, members)
    record = {"shard": shard.name, "index": shard.index, "plan_fingerprint": plan_fingerprint,
              "examples": sorted(members), "count": len(members), "sha256": sha, "bytes": size,
              "failures": failures, "warnings": warnings, "inputs": checksums,
              "hdris": {h: file_record(hdris[h]) for h in sorted({t.hdri_id for t in shard.examples} - {None})
                        if Path(hdris[h]).is_file()},
              "seconds": {stage: sum(timings.seconds.get(p, 0.0) for p in passes) for stage, passes in STAGES.items()},
              "passes": dict(timings.seconds),
              # The process's peak so far (Linux: KiB); for the memory figures of docs/reliability.md.
              "worker_peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
    try:
        shards.write_json_atomic(record_path(out, shard.name), record)
    except OSError as error:
        raise OutputError(_output_problem(error, record_path(out, shard.name))) from error
    return record


def _output_problem(error: OSError, path: Path) -> str:
    return f"cannot write {error.filename or path}: {error.strerror or error}"


def _check_budget(source: ScanSource, job: JobSpec, memory_budget: int | None, hdris: list[Path]) -> int | None:
    """The scan's estimated need in bytes, rendered under the largest of its HDRIs (ScanError when
    over the budget); None without a budget."""
    if not memory_budget:
        return None
    from dataprep.inputs.budget import check_scan, hdri_estimate
    lighting = max((hdri_estimate(p) for p in hdris), key=lambda e: e.bytes, default=None)
    return check_scan(source, job, memory_budget, extra=lighting).bytes


def _finish(sampler, camera, seed: int, layers: dict, meta: dict, job: JobSpec, timings: Timings) -> dict[str, bytes]:
    """On the finishing thread: one example's point samples and its encoded members."""
    points = timings.measure("points", sampler.result().sample, camera, job.points, seed)
    return timings.measure("encode", _encode, layers, meta, points, job.output.compression)


def _prepare(job: JobSpec, source: ScanSource):
    return prepare_scan(source, job.scans.max_faces or None, job.scans.target_height_m or None)


def _encode(layers, meta, points, compression) -> dict[str, bytes]:
    return {"exr": encode_example(layers, compression),
            "json": (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode(),
            "npz": shards.encode_npz(points)}
