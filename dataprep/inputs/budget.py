"""Memory budget per worker, and estimates of what an input costs, read from headers only.

The budget. `machine_memory` is what this job may use: the machine's MemTotal, or the memory
limit of this process's cgroup (v2 ``memory.max``, v1 ``memory.limit_in_bytes``, the smallest on
the path from its cgroup up) when that is smaller. `default_worker_memory(workers)` keeps
MAIN_RESERVE_FRACTION of it (at least MAIN_RESERVE_MIN, at most MAIN_RESERVE_MAX) for the main
process (planning, HDRI checks, the manifest) and the system, and splits the rest evenly between
the workers: (memory - reserve) // workers. A 24 GB machine (23.5 GiB) with 2 workers gives each 10.8 GiB;
a 3 GiB cgroup with 1 worker gives it 2.5 GiB.

The estimates never decode a pixel. A scan (`scan_estimate`) costs, at its peak (loading, then
rendering with the texture shared between the scan and Mitsuba):

    RENDERER_BASE                                  the worker with Mitsuba, trimesh, libigl loaded
  + TEXEL_BYTES x texels, per texture the scan may read (PIL header: width x height)
  + MESH_FILE_FACTOR x bytes of an OBJ (its readers allocate per record read)
    or VERTEX_BYTES x vertices + FACE_BYTES x faces (PLY header counts, glTF accessor counts)
  + POINT_BYTES x (surface + near points) per example in flight (job.points)
  + PIXEL_BYTES x pixels per example in flight (job.image.resolution), IN_FLIGHT examples

An HDRI (`hdri_estimate`) costs HDRI_TEXEL_BYTES x width x height (EXR dataWindow, or the
Radiance "-Y H +X W" line): the float32 map, Mitsuba's envmap copies and its sampling tables,
in the worker that renders under it (checking it costs a chunk of rows: `hdri.check_environment`).

Calibration (peak RSS of the worker process, ``dataprep render --workers 1``, one view, 4 spp,
Mitsuba 3.9.1 llvm, 2 cores, 2026-12-20; numbers from benchmarks/decode_memory.py and the same
runs):

    scan, job                                        measured peak   estimate
    spot (OBJ, 1024^2 PNG), 64 px                        0.32 GB       0.45 GB
    CesiumMan (GLB, 1024^2 JPEG), 64 px                  0.32 GB       0.44 GB
    synth person (256^2 texture), 64 px                  0.29 GB       0.45 GB
    synth person, 512 px, 1e6 surface points             0.72 GB       1.05 GB
    synth person, genuine 8192^2 texture, 64 px          2.18 GB       2.60 GB
    ellipsoid, 327,680 faces, 18 MB OBJ, 64 px           0.57 GB       0.84 GB
    the same as a 6.9 MB binary PLY, 64 px               0.51 GB       0.67 GB
    two small scans under a 16384x8192 EXR, 64 px       12.3 GB       13.4 GB (hdri_estimate)

Every estimate is above its measurement, by 0.1-0.4 GB or 1.1-1.6x.
"""
from __future__ import annotations

import io
import os
import re
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from dataprep.format.sizes import format_bytes
from dataprep.inputs.scan import ScanError

GiB = 1 << 30
MiB = 1 << 20
FALLBACK_MEMORY = 8 * GiB            # off Linux, when the OS reports nothing
MAIN_RESERVE_FRACTION = 0.125
MAIN_RESERVE_MIN = 512 * MiB
MAIN_RESERVE_MAX = 2 * GiB

RENDERER_BASE = 384 * MiB            # measured 0.29-0.32 GB for a small scan's whole render, + margin
# Per texel, whatever the bands: the scan's float32 RGB (12, shared with Mitsuba without a copy)
# and Mitsuba 3.9.1's own copy padded to RGBA float32 (16), + set-up temporaries (4). Loading
# (float32 12 + Pillow's decoded image 4) is below that.
TEXEL_BYTES = 32
MESH_FILE_FACTOR = 24                # bytes of memory per byte of OBJ text (trimesh, cleaning, normals, trees)
VERTEX_BYTES = 600                   # per vertex and per face of a PLY/glTF: trimesh, cleaning,
FACE_BYTES = 500                     # shading normals, libigl trees, the Mitsuba mesh
POINT_BYTES = 120                    # per point sample and example: float64 arrays and their temporaries
PIXEL_BYTES = 300                    # per pixel and example: layers, film, denoiser, EXR encoding
IN_FLIGHT = 3                        # examples rendered but not yet encoded (worker.MAX_UNFINISHED + 1)
# Per texel of an HDRI: measured 92 B for a worker rendering under it (our float32 map 12, and
# while Mitsuba 3.9.1 builds its envmap: its Bitmap copy, converted and padded copies and its
# tensor, 4 x 12, and its luminance sampling tables).
HDRI_TEXEL_BYTES = 100
HEADER_READ = 1 << 20                # bytes of an embedded image read to parse its header


@dataclass
class Estimate:
    """What an input will cost at most, in bytes, and what each part costs."""

    bytes: int
    parts: dict[str, int] = field(default_factory=dict)

    def describe(self, limit: int = 4) -> str:
        """'7.2 GiB (texture tex.png 12000x12000: 6.4 GiB, mesh ...: 0.4 GiB, ...)', largest parts first."""
        ranked = sorted(self.parts.items(), key=lambda item: -item[1])
        shown = ", ".join(f"{name}: {format_bytes(size)}" for name, size in ranked[:limit])
        more = f", {len(ranked) - limit} more" if len(ranked) > limit else ""
        return f"{format_bytes(self.bytes)} ({shown}{more})" if ranked else format_bytes(self.bytes)


# ----------------------------------------------------------------------------------- the budget

def _meminfo_total(meminfo: Path) -> int | None:
    try:
        text = meminfo.read_text()
    except OSError:
        return None
    match = re.search(r"^MemTotal:\s+(\d+)\s+kB", text, re.M)
    return int(match.group(1)) * 1024 if match else None


def _read_limit(path: Path) -> int | None:
    """A cgroup limit file's value in bytes; None for 'max', a missing file or nonsense."""
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _cgroup_limit(proc_cgroup: Path, cgroup_root: Path) -> int | None:
    """The smallest memory limit on the path from this process's cgroup up to the root."""
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        return None
    limits = []
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, relative = parts
        if controllers == "":                                   # cgroup v2
            base, name = cgroup_root, "memory.max"
        elif "memory" in controllers.split(","):                # cgroup v1
            base, name = cgroup_root / "memory", "memory.limit_in_bytes"
        else:
            continue
        folder = Path(relative.strip() or "/")
        for ancestor in (folder, *folder.parents):
            limit = _read_limit(base / str(ancestor).lstrip("/") / name)
            if limit is not None:
                limits.append(limit)
    return min(limits) if limits else None


def machine_memory(meminfo: Path = Path("/proc/meminfo"), proc_cgroup: Path = Path("/proc/self/cgroup"),
                   cgroup_root: Path = Path("/sys/fs/cgroup")) -> int:
    """Bytes this job may use: MemTotal, or this process's cgroup limit when set and smaller
    (a v1 'unlimited' is a huge number and so never the smaller). Off Linux: the physical memory
    that sysconf reports, else FALLBACK_MEMORY."""
    total = _meminfo_total(meminfo)
    if total is None:
        try:
            total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            total = FALLBACK_MEMORY
    limit = _cgroup_limit(proc_cgroup, cgroup_root)
    return min(total, limit) if limit else total


def default_worker_memory(workers: int, memory: int | None = None) -> int:
    """The default per-worker budget (module docstring): what is left of `memory` (default
    `machine_memory()`) after the main process's reserve, split between `workers` (0: the work
    runs in the main process, which then has it all)."""
    memory = machine_memory() if memory is None else memory
    reserve = min(MAIN_RESERVE_MAX, max(MAIN_RESERVE_MIN, int(memory * MAIN_RESERVE_FRACTION)))
    return max(0, memory - reserve) // max(1, workers)


# ---------------------------------------------------------------------------------- estimates

def _image_header(path: Path, data: bytes | None = None) -> tuple[int, int, int]:
    """(width, height, bands) from an image's header; PIL's open reads no pixels."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            # Over ~89 Mpx PIL warns of a decompression bomb: the estimate is what judges the size.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data) if data is not None else path) as image:
                return image.size[0], image.size[1], len(image.getbands())
    except Image.DecompressionBombError as error:
        raise ScanError(path, f"texture is too large to decode ({error})") from None
    except Exception as error:  # noqa: BLE001 - PIL raises anything for a bad header
        raise ScanError(path, f"cannot read the texture's header ({type(error).__name__}: {error})") from None


def _texture_part(parts: dict, path: Path, label: str, header: tuple[int, int, int]) -> None:
    width, height, _ = header
    # A texture costs its float32 RGB whatever its bands (grey and RGBA become RGB).
    parts[f"texture {label} {width}x{height}"] = width * height * TEXEL_BYTES


def _gltf_images(path: Path, document: dict) -> list[tuple[str, tuple[int, int, int]]]:
    """(label, header) of every image a glTF/GLB holds: embedded in a bufferView (only the first
    HEADER_READ bytes are read), a data: URI, or a file beside it."""
    import base64
    from urllib.parse import unquote

    images = document.get("images") if isinstance(document.get("images"), list) else []
    views = document.get("bufferViews") if isinstance(document.get("bufferViews"), list) else []
    found = []
    for k, image in enumerate(images):
        if not isinstance(image, dict):
            continue
        label = image.get("name") or image.get("uri") or f"image {k} of {path.name}"
        if isinstance(image.get("uri"), str):
            uri = image["uri"]
            if uri.startswith("data:"):
                try:
                    data = base64.b64decode(uri.split(",", 1)[1][: 4 * HEADER_READ // 3 + 4])
                except (IndexError, ValueError):
                    raise ScanError(path, f"image {k}: malformed data: URI") from None
                found.append((f"image {k} of {path.name}", _image_header(path, data)))
            else:
                found.append((uri, _image_header(path.parent / unquote(uri))))
        elif isinstance(image.get("bufferView"), int) and 0 <= image["bufferView"] < len(views):
            found.append((label, _image_header(path, _view_head(path, document, views[image["bufferView"]]))))
    return found


def _view_head(path: Path, document: dict, view: dict) -> bytes:
    """The first HEADER_READ bytes of a bufferView (of the GLB's binary chunk or a buffer file)."""
    from urllib.parse import unquote

    buffers = document.get("buffers") if isinstance(document.get("buffers"), list) else []
    index, offset = view.get("buffer", 0), view.get("byteOffset", 0)
    length = min(view.get("byteLength", 0), HEADER_READ)
    buffer = buffers[index] if isinstance(index, int) and 0 <= index < len(buffers) else {}
    uri = buffer.get("uri") if isinstance(buffer, dict) else None
    if isinstance(uri, str) and uri.startswith("data:"):
        import base64
        return base64.b64decode(uri.split(",", 1)[1])[offset:offset + length]
    target = path.parent / unquote(uri) if isinstance(uri, str) else path
    with open(target, "rb") as f:
        if uri is None:      # the GLB's binary chunk follows its JSON chunk
            f.seek(12)
            json_length = struct.unpack("<I", f.read(4))[0]
            f.seek(20 + json_length + 8 + offset)
        else:
            f.seek(offset)
        return f.read(length)


def _mesh_parts(source, parts: dict) -> None:
    from dataprep.inputs.mesh_files import check_accessors
    from dataprep.inputs.scans import gltf_document

    path = source.mesh
    fmt = path.suffix.lower()
    if fmt == ".obj":
        parts[f"mesh {path.name} ({format_bytes(path.stat().st_size)} of OBJ)"] = path.stat().st_size * MESH_FILE_FACTOR
        return
    vertices = faces = 0
    if fmt == ".ply":
        with open(path, "rb") as f:
            header = f.read(65536).split(b"end_header")[0].decode("latin-1")
        counts = dict(re.findall(r"^element\s+(\w+)\s+(\d+)\s*$", header, re.M))
        vertices, faces = int(counts.get("vertex", 0)), int(counts.get("face", 0))
    elif fmt in (".glb", ".gltf"):
        document = gltf_document(path)
        if document is None:
            return                              # the loader's integrity check names what is wrong
        check_accessors(path, document)         # every count below is bounded by bytes
        accessors = document.get("accessors", [])
        for mesh in document.get("meshes", []) if isinstance(document.get("meshes"), list) else []:
            for primitive in mesh.get("primitives", []) if isinstance(mesh, dict) else []:
                position = primitive.get("attributes", {}).get("POSITION")
                if isinstance(position, int) and 0 <= position < len(accessors):
                    vertices += accessors[position]["count"]
                    indices = primitive.get("indices")
                    faces += (accessors[indices]["count"] // 3 if isinstance(indices, int)
                              and 0 <= indices < len(accessors) else accessors[position]["count"] // 3)
    parts[f"mesh {path.name} ({vertices} vertices, {faces} faces)"] = vertices * VERTEX_BYTES + faces * FACE_BYTES


def scan_estimate(source, job) -> Estimate:
    """What loading and rendering the scan of `source` (scans.ScanSource) for `job` (jobs.JobSpec)
    costs at most, from headers only (module docstring); ScanError when a header is unreadable or
    names a file outside the scan (the same rule as loading)."""
    from dataprep.inputs.scans import gltf_document, named_textures, loose_textures

    if source.problem is not None:
        raise source.problem
    path = source.mesh
    if path is None or not path.is_file():
        raise ScanError(path or source.folder, "mesh file not found")
    parts = {"renderer": RENDERER_BASE}
    named, _ = named_textures(source)
    textures = ([source.albedo] if source.albedo is not None else []) + named
    if not textures and path.suffix.lower() in (".obj", ".ply"):
        textures = loose_textures(source.folder, source.texture_prefix)
    for texture in dict.fromkeys(textures):
        if texture.is_file():
            _texture_part(parts, texture, texture.name, _image_header(texture))
    if path.suffix.lower() in (".glb", ".gltf"):
        for label, header in _gltf_images(path, gltf_document(path) or {}):
            _texture_part(parts, path, label, header)
    _mesh_parts(source, parts)
    points = job.points.surface + job.points.near
    if points:
        parts[f"points ({points} per example)"] = IN_FLIGHT * points * POINT_BYTES
    pixels = job.image.resolution ** 2
    parts[f"images ({job.image.resolution}x{job.image.resolution})"] = IN_FLIGHT * pixels * PIXEL_BYTES
    return Estimate(sum(parts.values()), parts)


def _refuse(path: Path, estimate: Estimate, budget: int, what: str) -> None:
    if estimate.bytes > budget:
        raise ScanError(path, f"needs an estimated {estimate.describe()} {what}, over the worker memory "
                              f"budget of {format_bytes(budget)} (--worker-memory)")


def check_scan(source, job, budget: int, extra: Estimate | None = None) -> Estimate:
    """`scan_estimate` (plus `extra`, e.g. the largest HDRI the scan is rendered under), or
    ScanError naming the scan, the estimate, what dominates it, the budget and the setting when it
    is over `budget` bytes."""
    estimate = scan_estimate(source, job)
    if extra is not None:
        estimate = Estimate(estimate.bytes + extra.bytes, {**estimate.parts, **extra.parts})
    _refuse(source.mesh, estimate, budget, "to load and render")
    return estimate


def _hdri_size(path: Path) -> tuple[int, int]:
    """(width, height) from an EXR's dataWindow or a Radiance file's resolution line."""
    if path.suffix.lower() == ".exr":
        import OpenEXR

        try:
            with OpenEXR.File(str(path), header_only=True) as exr:
                window = exr.header()["dataWindow"]
        except Exception as error:  # noqa: BLE001 - OpenEXR raises RuntimeError with its own words
            raise ScanError(path, f"unreadable HDRI header ({str(error).strip()[:200]})") from None
        (x0, y0), (x1, y1) = window
        return int(x1) - int(x0) + 1, int(y1) - int(y0) + 1
    with open(path, "rb") as f:
        head = f.read(64 * 1024)
    for line in head.split(b"\n")[1:]:
        match = re.fullmatch(rb"\s*([-+])([XY])\s+(\d+)\s+([-+])([XY])\s+(\d+)\s*", line)
        if match:
            first, second = int(match.group(3)), int(match.group(6))
            return (second, first) if match.group(2) == b"Y" else (first, second)
    raise ScanError(path, "unreadable HDRI header (no Radiance resolution line such as '-Y 512 +X 1024')")


def hdri_estimate(path: Path) -> Estimate:
    """What loading and rendering under the HDRI at `path` costs at most, from its header."""
    path = Path(path)
    width, height = _hdri_size(path)
    return Estimate(width * height * HDRI_TEXEL_BYTES,
                    {f"HDRI {path.name} {width}x{height}": width * height * HDRI_TEXEL_BYTES})


def check_hdri(path: Path, budget: int) -> Estimate:
    """`hdri_estimate`, or ScanError naming the file when it is over `budget` bytes."""
    estimate = hdri_estimate(path)
    _refuse(Path(path), estimate, budget, "to load and render under")
    return estimate
