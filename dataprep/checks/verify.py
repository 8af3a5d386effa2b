"""Check a rendered dataset folder against its manifest and against docs/format.md.

``verify_dataset(out)`` reads ``out/manifest.json`` and every shard it lists, and returns a
:class:`VerifyReport`. It never raises on bad data, whatever the bytes: every unreadable,
mismatched or out-of-range thing becomes one line of ``report.problems``, and any exception
while reading one shard or member becomes a problem naming that shard or member (with the
exception's type). Shards are read with the bounded readers of shards.py (member and npz sizes,
JSON depth, EXR data windows; the manifest's recorded size bounds its shard), so no file can make
it allocate more than their documented maxima. numpy + OpenEXR + the standard library only, like
the readers in shards.py.

Message format: ``"<file>: <what is wrong>"`` or, for one example, ``"<file>: <key>: <what>"``,
where ``<file>`` is the name relative to the dataset folder (``manifest.json``,
``shard-000003.tar``). Where pixels are at fault the message gives how many and the first
one as ``(row, col)``.

Problems (``report.ok`` is False):

- ``manifest.json`` missing, not JSON, or not the expected layout (then the ``*.tar`` on disk
  are still decoded and value-checked, without the manifest comparisons);
- a listed shard that is missing, whose size or sha256 differs from the manifest, whose tar
  example keys (in order) differ from the manifest's ``examples`` or ``count``, or that cannot
  be read as a tar; an example key that appears twice (in one shard or across shards);
- a visible ``*.tar`` in the folder that the manifest does not list (readers that glob
  ``*.tar`` would take it in);
- an example that does not decode, lacks a schema layer, has the wrong resolution (the job's
  ``image.resolution``), wrong ``schema_version``/``example_id``/camera size/job fingerprint in
  its JSON, a camera that ``shards.camera_problems`` refuses (NaN or inf in ``K`` or
  ``cam_to_world``, a non-rigid ``cam_to_world``, non-positive focal lengths: what the model's
  loader refuses), wrong or missing point arrays, or any value outside docs/format.md (see
  :func:`check_layers` and :func:`check_points`); a raw ``rgb_noisy`` layer or a
  ``render.denoise`` record where the manifest's job does not ask for one, or none where it does;
  a ``render.band`` record that differs from the job's band keys, or whose pixel count differs
  from the band the example's own mask and ``rgb.A`` give (:func:`check_band`);

Warnings (``report.warnings``; ``report.ok`` stays True): hidden ``.<name>.<pid>.partial``
files (what an interrupted writer leaves; they never carry a final name, so no reader takes
them, and the next render of that shard removes them), failures recorded in the manifest (the
dataset is consistent but lacks those examples), and point arrays not in ``POINT_ARRAYS``.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dataprep.format.exr import ExrError, decode_example
from dataprep.format.manifest import MANIFEST
from dataprep.format.point_arrays import POINT_ARRAYS
from dataprep.format.silhouette_band import band_pixels
from dataprep.format.schema import LAYERS, OBSERVATION_LAYERS, OPTIONAL_LAYERS, SCHEMA_VERSION
from dataprep.format.shards import (EXTENSIONS, ShardError, camera_problems, check_exr_size, decode_json, decode_npz, file_sha256,
                     iter_members)

NORMAL_TOLERANCE = 1e-2        # |n| - 1 for half-precision normal maps
POINT_NORMAL_TOLERANCE = 1e-3  # |n| - 1 for float32 point normals
DEPTH_ORDER_TOLERANCE = 1e-4   # depth_front <= depth_back + this (metres)


@dataclass
class VerifyReport:
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    examples: int = 0      # examples read from the shards (whether or not they passed)
    shards: int = 0        # shard files opened

    @property
    def ok(self) -> bool:
        return not self.problems


def _first(bad: np.ndarray) -> str:
    """' (N pixels, first at (row, col))' for a boolean (H, W) image of faults."""
    rows, cols = np.nonzero(bad)
    return f"{len(rows)} pixels, first at ({rows[0]}, {cols[0]})"


def check_layers(layers: dict[str, np.ndarray], resolution: int | None = None) -> list[str]:
    """What is wrong with one example's decoded layers (messages without file or key)."""
    problems = []
    missing = [layer.name for layer in LAYERS if layer.name not in layers]
    if missing:
        return [f"EXR lacks layers {missing}"]
    shapes = {name: layers[name].shape[:2] for name in layers}
    shape = shapes["mask"]
    if any(s != shape for s in shapes.values()):
        return [f"layers differ in size: {shapes}"]
    if resolution is not None and shape != (resolution, resolution):
        problems.append(f"resolution {shape[1]}x{shape[0]}, the job's image.resolution is {resolution}")
    finite = True
    for layer in LAYERS + tuple(o for o in OPTIONAL_LAYERS if o.name in layers):
        ok = np.isfinite(layers[layer.name]).all(axis=-1)
        if not ok.all():
            problems.append(f"{layer.name} is not finite at {_first(~ok)}")
            finite = False
    if not finite:
        return problems  # the value checks below would only repeat the NaNs
    mask = layers["mask"][..., 0]
    binary = (mask == 0) | (mask == 1)
    if not binary.all():
        problems.append(f"mask is not 0 or 1 at {_first(~binary)} (value {mask[~binary][0]:g})")
    fg, bg = mask == 1, mask == 0
    for side in ("front", "back"):
        normal = layers[f"normal_{side}"]
        off = np.abs(np.linalg.norm(normal, axis=-1) - 1) > NORMAL_TOLERANCE
        bad = fg & off
        if bad.any():
            length = float(np.linalg.norm(normal[bad][0]))
            problems.append(f"normal_{side} is not unit length where mask = 1 at {_first(bad)} (|n| = {length:.4f})")
        albedo = layers[f"albedo_{side}"]
        bad = fg & ((albedo < 0) | (albedo > 1)).any(axis=-1)
        if bad.any():
            problems.append(f"albedo_{side} is outside [0, 1] where mask = 1 at {_first(bad)}")
    front, back = layers["depth_front"][..., 0], layers["depth_back"][..., 0]
    bad = fg & ~(front > 0)
    if bad.any():
        problems.append(f"depth_front is not > 0 where mask = 1 at {_first(bad)} (value {front[bad][0]:g})")
    bad = fg & (front > back + DEPTH_ORDER_TOLERANCE)
    if bad.any():
        problems.append(f"depth_back < depth_front where mask = 1 at {_first(bad)} "
                        f"(front {front[bad][0]:.6g}, back {back[bad][0]:.6g})")
    for layer in OBSERVATION_LAYERS:
        bad = bg & (layers[layer.name] != layer.background).any(axis=-1)
        if bad.any():
            problems.append(f"{layer.name} is not background ({layer.background:g}) where mask = 0 at {_first(bad)}")
    alpha = layers["rgb"][..., 3]
    bad = (alpha < 0) | (alpha > 1)
    if bad.any():
        problems.append(f"rgb.A is outside [0, 1] at {_first(bad)} (value {alpha[bad][0]:g})")
    if "rgb_noisy" in layers:  # the raw RGB beside a denoised one: the denoiser never touches coverage
        bad = layers["rgb_noisy"][..., 3] != alpha
        if bad.any():
            problems.append(f"rgb_noisy.A differs from rgb.A at {_first(bad)}")
    for name in ("rgb", "rgb_noisy") if "rgb_noisy" in layers else ("rgb",):
        colour = layers[name][..., :3]
        bad = (colour < 0).any(axis=-1)
        if bad.any():
            problems.append(f"{name} is negative at {_first(bad)}")
        bad = (alpha == 0) & (colour != 0).any(axis=-1)
        if bad.any():
            problems.append(f"{name} is not premultiplied: non-zero where rgb.A = 0 at {_first(bad)}")
    return problems


_ARRAYS = {array.name: array for array in POINT_ARRAYS}


def check_points(points: dict[str, np.ndarray], settings: dict | None = None) -> tuple[list[str], list[str]]:
    """(problems, warnings) of one example's point arrays; ``settings`` is the job's ``points``
    table (``surface``, ``near_per_sigma``, ``sigmas_m``, ``uniform``) when known."""
    problems, warnings = [], []
    missing = [name for name in _ARRAYS if name not in points]
    if missing:
        problems.append(f"npz lacks arrays {missing}")
    extra = sorted(set(points) - set(_ARRAYS))
    if extra:
        warnings.append(f"npz has arrays not in POINT_ARRAYS: {extra}")
    counts: dict[str, int] = {}  # "Ns" / "Nn" -> length
    good = {}
    for name, declared in _ARRAYS.items():
        if name not in points:
            continue
        array = points[name]
        symbol = declared.shape[0]
        if array.dtype != np.dtype(declared.dtype):
            problems.append(f"npz {name} is {array.dtype}, expected {np.dtype(declared.dtype)}")
            continue
        if array.shape[1:] != declared.shape[1:]:
            problems.append(f"npz {name} has shape {array.shape}, expected {declared.shape_text}")
            continue
        if counts.setdefault(symbol, len(array)) != len(array):
            problems.append(f"npz {name} has {len(array)} rows, other {symbol} arrays have {counts[symbol]}")
            continue
        good[name] = array
    if settings is not None:
        try:
            expected = {"Ns": int(settings["surface"]),
                        "Nn": len(settings["sigmas_m"]) * int(settings["near_per_sigma"]) + int(settings["uniform"])}
        except (KeyError, TypeError, ValueError):
            expected = {}
        for symbol, n in counts.items():
            if symbol in expected and n != expected[symbol]:
                problems.append(f"npz has {n} {symbol} points, the job's [points] asks for {expected[symbol]}")
    for name, array in good.items():
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            problems.append(f"npz {name} is not finite in {int((~np.isfinite(array)).any(axis=-1).sum())} rows")
            good[name] = None
    if good.get("surface_normal") is not None:
        off = np.abs(np.linalg.norm(good["surface_normal"], axis=1) - 1) > POINT_NORMAL_TOLERANCE
        if off.any():
            problems.append(f"npz surface_normal is not unit length in {int(off.sum())} rows "
                            f"(first {int(np.argmax(off))})")
    for name in ("surface_albedo", "near_albedo"):
        if good.get(name) is not None and ((good[name] < 0) | (good[name] > 1)).any():
            problems.append(f"npz {name} is outside [0, 1]")
    if good.get("near_inside") is not None and (good["near_inside"] > 1).any():
        problems.append(f"npz near_inside is not 0 or 1 in {int((good['near_inside'] > 1).sum())} rows")
    if good.get("near_kind") is not None and settings is not None and isinstance(settings.get("sigmas_m"), list):
        kinds = len(settings["sigmas_m"])
        if (good["near_kind"] > kinds).any():
            problems.append(f"npz near_kind exceeds {kinds} (len(sigmas_m))")
    return problems, warnings


def check_meta(key: str, meta, resolution: int | None, job_fingerprint: str | None) -> list[str]:
    if not isinstance(meta, dict):
        return ["JSON is not an object"]
    problems = []
    if meta.get("schema_version") != SCHEMA_VERSION:
        problems.append(f"JSON schema_version is {meta.get('schema_version')!r}, expected {SCHEMA_VERSION!r}")
    if meta.get("example_id") != key:
        problems.append(f"JSON example_id is {meta.get('example_id')!r}, not the member key")
    camera = meta.get("camera")
    if resolution is not None and isinstance(camera, dict):
        if (camera.get("width"), camera.get("height")) != (resolution, resolution):
            problems.append(f"JSON camera is {camera.get('width')}x{camera.get('height')}, "
                            f"the job's image.resolution is {resolution}")
    elif not isinstance(camera, dict):
        problems.append("JSON has no camera")
    if isinstance(camera, dict):
        problems.extend(f"JSON {p}" for p in camera_problems(camera))
    if job_fingerprint is not None and meta.get("job_fingerprint") != job_fingerprint:
        problems.append(f"JSON job_fingerprint {str(meta.get('job_fingerprint'))[:12]} is not the manifest's "
                        f"{job_fingerprint[:12]}")
    return problems


def _strip(message: str, path: Path) -> str:
    """A ShardError/ExrError message without its leading absolute path (we prefix the name)."""
    text = str(message)
    for prefix in (f"{path}:", str(path)):
        if text.startswith(prefix):
            return text[len(prefix):].lstrip(": ")
    return text


class _Context:
    def __init__(self, out: Path, report: VerifyReport, manifest: dict | None):
        self.out, self.report = out, report
        job = manifest.get("job") if isinstance(manifest, dict) else None
        job = job if isinstance(job, dict) else {}
        resolution = (job.get("image") or {}).get("resolution") if isinstance(job.get("image"), dict) else None
        self.resolution = resolution if isinstance(resolution, int) else None
        points = job.get("points")
        self.points = points if isinstance(points, dict) else None
        # What the job's [render] says about denoising (None where the manifest does not say).
        render = job.get("render") if isinstance(job.get("render"), dict) else {}
        denoise = render.get("denoise", "none" if render else None)
        self.denoised = None if denoise is None else denoise != "none"
        self.keep_noisy = None if denoise is None else self.denoised and render.get("keep_noisy") is True
        # (band_width, band_spp) of the job's band pass, (0, 0) for none; None where the manifest does not say.
        self.band = (render.get("band_width", 0), render.get("band_spp", 0)) if render else None
        fingerprint = manifest.get("job_fingerprint") if isinstance(manifest, dict) else None
        self.fingerprint = fingerprint if isinstance(fingerprint, str) else None
        self.seen: dict[str, str] = {}  # example key -> shard name


def _check_example(ctx: _Context, name: str, key: str, members: dict[str, bytes]) -> None:
    report = ctx.report
    where = f"{name}: {key}"
    if key in ctx.seen:
        report.problems.append(f"{where}: key appears twice (also in {ctx.seen[key]})")
    else:
        ctx.seen[key] = name
    missing = [ext for ext in EXTENSIONS if ext not in members]
    if missing:
        report.problems.append(f"{where}: lacks members {[f'{key}.{e}' for e in missing]}")
    layers = meta = None
    if "exr" in members:
        try:
            check_exr_size(members["exr"], f"{key}.exr")
            layers = decode_example(members["exr"], f"{key}.exr")
        except (ExrError, ShardError, OSError) as error:
            report.problems.append(f"{where}: {error}")
        else:
            report.problems.extend(f"{where}: {p}" for p in check_layers(layers, ctx.resolution))
            if ctx.keep_noisy is not None and ("rgb_noisy" in layers) != ctx.keep_noisy:
                report.problems.append(f"{where}: layer rgb_noisy is {'missing' if ctx.keep_noisy else 'present'}, "
                                       f"but the job's keep_noisy is {'true' if ctx.keep_noisy else 'false'}")
    if "json" in members:
        try:
            meta = decode_json(members["json"], f"{key}.json")
        except ShardError as error:
            report.problems.append(f"{where}: {error}")
        else:
            report.problems.extend(f"{where}: {p}" for p in check_meta(key, meta, ctx.resolution, ctx.fingerprint))
            recorded = meta.get("render", {}).get("denoise") if isinstance(meta.get("render"), dict) else None
            if ctx.denoised is not None and (recorded is not None) != ctx.denoised:
                report.problems.append(f"{where}: render.denoise is {'null' if recorded is None else 'set'}, but the "
                                       f"job's denoise is {'oidn' if ctx.denoised else 'none'}")
    if meta is not None:
        report.problems.extend(f"{where}: {p}" for p in check_band(meta, layers, ctx.band))
    if "npz" in members:
        try:
            points = decode_npz(members["npz"], f"{key}.npz")
        except ShardError as error:
            report.problems.append(f"{where}: {error}")
        else:
            problems, warnings = check_points(points, ctx.points)
            report.problems.extend(f"{where}: {p}" for p in problems)
            report.warnings.extend(f"{where}: {w}" for w in warnings)


def check_band(meta: dict, layers: dict | None, job_band: tuple | None) -> list[str]:
    """An example's ``render.band`` record against its job's band keys and its own layers: the band
    is a function of the stored mask and rgb.A (dataprep.render.band), so its pixel count is recounted."""
    render = meta.get("render") if isinstance(meta.get("render"), dict) else {}
    record = render.get("band")
    if record is None:
        return [] if job_band in (None, (0, 0)) else [f"render.band is null, but the job's band_width, band_spp "
                                                        f"are {job_band[0]}, {job_band[1]}"]
    if not isinstance(record, dict) or not all(isinstance(record.get(k), int) for k in ("width", "spp", "pixels")):
        return [f"render.band must record the integers width, spp and pixels, got {record!r}"]
    problems = []
    if job_band is not None and (record["width"], record["spp"]) != tuple(job_band):
        problems.append(f"render.band has width {record['width']}, spp {record['spp']}, but the job's band_width, "
                        f"band_spp are {job_band[0]}, {job_band[1]}")
    if layers is not None and "rgb" in layers and "mask" in layers:
        pixels = band_pixels(layers["mask"][..., 0], layers["rgb"][..., 3], record["width"])
        if len(pixels) != record["pixels"]:
            problems.append(f"render.band.pixels is {record['pixels']}, but the mask and rgb.A give a band of "
                            f"{len(pixels)} pixels at width {record['width']}")
        # A band kept raw under a denoiser is, pixel for pixel, the raw RGB where that was kept.
        if record.get("denoised") is False and render.get("denoise") is not None and "rgb_noisy" in layers:
            differs = (layers["rgb"].reshape(-1, 4)[pixels] != layers["rgb_noisy"].reshape(-1, 4)[pixels]).any(axis=1)
            if differs.any():
                row, col = divmod(int(pixels[np.flatnonzero(differs)[0]]), layers["rgb"].shape[1])
                problems.append(f"render.band says the band kept its raw samples, but rgb differs from rgb_noisy at "
                                f"band pixel (row {row}, column {col})")
    return problems


def _check_shard(ctx: _Context, name: str, entry: dict | None) -> None:
    """Decode every example of one shard; compare with its manifest entry when given."""
    report, path = ctx.report, ctx.out / name
    if not path.is_file():
        report.problems.append(f"{name}: listed in the manifest but missing")
        return
    report.shards += 1
    if entry is not None:
        size = path.stat().st_size
        if entry.get("bytes") != size:
            report.problems.append(f"{name}: size {size} bytes, the manifest says {entry.get('bytes')}")
        else:
            try:
                sha = file_sha256(path)
            except OSError as error:
                report.problems.append(f"{name}: cannot read ({error})")
                return
            if sha != entry.get("sha256"):
                report.problems.append(f"{name}: sha256 {sha[:16]}... differs from the manifest's "
                                       f"{str(entry.get('sha256'))[:16]}...")
    keys = []
    recorded = entry.get("bytes") if entry is not None else None
    # The manifest's size bounds what is read of the shard (a file that grew is still read only
    # as far as the manifest says; the size mismatch is reported above).
    shard_bytes = recorded if isinstance(recorded, int) and not isinstance(recorded, bool) and recorded >= 0 else None
    try:
        for key, members in iter_members(path, shard_bytes=shard_bytes):
            keys.append(key)
            report.examples += 1
            try:
                _check_example(ctx, name, key, members)
            except Exception as error:  # noqa: BLE001 - a verifier reports, it does not crash
                report.problems.append(f"{name}: {key}: unexpected {type(error).__name__} while checking: {error}")
    except ShardError as error:
        report.problems.append(f"{name}: {_strip(error, path)}")
    except Exception as error:  # noqa: BLE001 - iter_members raises ShardError; anything else is a bug, reported
        report.problems.append(f"{name}: unexpected {type(error).__name__} after key {keys[-1] if keys else None!r}: "
                               f"{error}")
    if entry is None:
        return
    listed = entry.get("examples")
    if not isinstance(listed, list):
        report.problems.append(f"{name}: the manifest entry has no examples list")
    elif keys != listed:
        extra = [k for k in keys if k not in listed]
        absent = [k for k in listed if k not in keys]
        detail = []
        if extra:
            detail.append(f"not in the manifest: {extra[:5]}")
        if absent:
            detail.append(f"in the manifest but not in the tar: {absent[:5]}")
        if not detail:
            detail.append("same keys in another order")
        report.problems.append(f"{name}: tar example keys differ from the manifest ({'; '.join(detail)})")
    if entry.get("count") != len(keys):
        report.problems.append(f"{name}: tar holds {len(keys)} example(s), "
                               f"the manifest's count is {entry.get('count')}")
    if isinstance(listed, list) and entry.get("count") != len(listed):
        report.problems.append(f"{name}: the manifest's count {entry.get('count')} is not the length of its "
                               f"examples list ({len(listed)})")


_SAFE_NAME = re.compile(r"^[^/\\.][^/\\]*\.tar$")


def _load_manifest(out: Path, report: VerifyReport) -> dict | None:
    path = out / MANIFEST
    if not path.is_file():
        report.problems.append(f"{MANIFEST}: missing")
        return None
    try:
        manifest = json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError) as error:
        report.problems.append(f"{MANIFEST}: does not parse ({type(error).__name__}: {error})")
        return None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("shards"), list) \
            or not all(isinstance(s, dict) for s in manifest["shards"]):
        report.problems.append(f"{MANIFEST}: not a dataset manifest (no list of shards)")
        return None
    job = manifest.get("job")
    resolution = job.get("image", {}).get("resolution") if isinstance(job, dict) and \
        isinstance(job.get("image"), dict) else None
    if not isinstance(resolution, int):
        report.problems.append(f"{MANIFEST}: no job.image.resolution, image sizes are not checked")
    return manifest


def _check_totals(ctx: _Context, manifest: dict) -> None:
    """The manifest's totals and failures against its shards and what the shards hold."""
    report = ctx.report
    total = sum(s.get("count") for s in manifest["shards"] if isinstance(s.get("count"), int))
    if manifest.get("num_examples") != total:
        report.problems.append(f"{MANIFEST}: num_examples is {manifest.get('num_examples')}, "
                               f"the shards' counts add up to {total}")
    failures = manifest.get("failures") or []
    if not isinstance(failures, list):
        report.problems.append(f"{MANIFEST}: failures is not a list")
        return
    if failures:
        failed = [k for f in failures if isinstance(f, dict) and isinstance(f.get("examples"), list)
                  for k in f["examples"] if isinstance(k, str)]
        report.warnings.append(f"{MANIFEST}: {len(failures)} recorded failures ({len(failed)} examples not "
                               f"rendered)")
        for key in failed:
            if key in ctx.seen:
                report.problems.append(f"{ctx.seen[key]}: {key}: recorded as failed in the manifest but present")


def _guarded(report: VerifyReport, where: str, check, *args) -> None:
    """Run one check; an exception it raises becomes a problem naming ``where`` (the checks read
    untrusted bytes and manifests: the report must survive whatever they hold)."""
    try:
        check(*args)
    except Exception as error:  # noqa: BLE001 - a verifier reports, it does not crash
        report.problems.append(f"{where}: unexpected {type(error).__name__} while checking: {error}")


def verify_dataset(out: Path) -> VerifyReport:
    """Check ``out`` (a dataset folder with manifest.json); never raises on bad data."""
    out = Path(out)
    report = VerifyReport()
    if not out.is_dir():
        report.problems.append(f"{out}: not a folder")
        return report
    manifest = _load_manifest(out, report)
    ctx = _Context(out, report, manifest)
    on_disk = sorted(p.name for p in out.glob("*.tar") if not p.name.startswith("."))
    if manifest is None:
        for name in on_disk:  # still say what is wrong inside them
            _guarded(report, name, _check_shard, ctx, name, None)
        return report
    listed = []
    for entry in manifest["shards"]:
        name = entry.get("name")
        if not isinstance(name, str) or not _SAFE_NAME.match(name):
            report.problems.append(f"{MANIFEST}: shard name {name!r} is not a plain .tar file name")
            continue
        if name in listed:
            report.problems.append(f"{name}: listed twice in the manifest")
            continue
        listed.append(name)
        _guarded(report, name, _check_shard, ctx, name, entry)
    for name in on_disk:
        if name not in listed:
            report.problems.append(f"{name}: a tar in the dataset folder that the manifest does not list")
    _guarded(report, MANIFEST, _check_totals, ctx, manifest)
    for leftover in sorted(out.glob(".*.partial")):
        report.warnings.append(f"{leftover.name}: leftover of an interrupted writer (not data; delete it "
                               f"or re-run the render)")
    return report
