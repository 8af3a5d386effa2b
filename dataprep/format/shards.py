"""WebDataset-compatible tar shards: deterministic, atomic writing and strict, bounded reading.

numpy + OpenEXR + the standard library only (the model reads shards through this module).

A shard is a POSIX tar in pax format (docs/shards.md). Each example contributes three members
under one key without dots (WebDataset splits a member name at its first dot into key and
extension): ``<key>.exr`` (the layers, see schema.py), ``<key>.json`` (metadata) and
``<key>.npz`` (the 3D point samples). Members are written in key order with fixed
mtime/uid/gid/mode, so the same examples always give the same bytes. A shard is written to a
hidden ``.<name>.<pid>.partial`` file, fsynced and renamed into place: a file under its final
name is always complete.

Reading trusts no number in a file before checking it against the bytes that back it and
against the documented maxima below: a member's size against what the file has left, an npz
member's inflated size and array header against each other, an EXR's data window against
MAX_EXR_DECODED_BYTES. Everything malformed is a :class:`ShardError` naming the shard (and
member); nothing a file says can make a reader allocate more than those maxima.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import OpenEXR

from dataprep.format.exr import ExrError, decode_example

EXTENSIONS = ("exr", "json", "npz")
SHARD_PATTERN = "shard-{index:06d}.tar"

# Reading bounds (docs/shards.md, "Reading"). The largest example anyone renders here is 1024^2
# with every layer of schema.py: 50 bytes a pixel stored uncompressed (21 half + 2 float
# channels), 50 MiB; 92 MiB decoded to float32 (23 channels). paper_512's points npz is ~1 MB.
# Both maxima admit a 4096^2 example with every layer (800 MiB stored, 1.47 GiB as float32):
# 16x the pixels of the largest real one.
MAX_MEMBER_BYTES = 1 << 30          # a member's bytes in the tar; an npz's arrays once inflated
MAX_EXR_DECODED_BYTES = 2 << 30     # an EXR's pixels at 4 bytes a channel (what verify decodes)
MAX_JSON_BYTES = 16 << 20           # an example's metadata is ~3 KB; json.loads costs ~10x its size
MAX_NPZ_ARRAYS = 1024               # arrays in one npz (point_arrays.POINT_ARRAYS has 7)
# One read tarfile makes for a header's own data (PAX records, GNU long names): it reads as much
# as the header says, in one allocation. A 250-byte key's PAX record is ~270 bytes.
MAX_TAR_HEADER_BYTES = 1 << 20
# cam_to_world: |R^T R - I| and the last row's distance from (0, 0, 0, 1). Poses are written in
# float64 (errors ~1e-15); 1e-4 also accepts a writer that rounded them to float32 (~1e-7) and
# refuses any scale or shear a reader would silently apply to every point.
RIGID_TOLERANCE = 1e-4


class ShardError(ValueError):
    """A shard that cannot be read as a dataset shard; names the file (and member) and the reason."""


def shard_name(index: int) -> str:
    return SHARD_PATTERN.format(index=index)


# Point arrays written uncompressed (ZIP_STORED) in the .npz: float32 positions and unit normals
# have near-random mantissas, so deflate saves little of them at most of the encoding's cost; the
# other arrays deflate well (docs/performance.md, "Render: the points stage"). np.load reads either kind of member.
NPZ_STORED = frozenset({"surface_xyz", "surface_normal", "near_xyz"})


def encode_npz(arrays: dict[str, np.ndarray], stored: frozenset[str] = NPZ_STORED, level: int | None = None) -> bytes:
    """An .npz (np.load reads it) with fixed member timestamps, so equal arrays give equal bytes
    (np.savez stamps members with the current time). Members named in ``stored`` are stored,
    the others deflated (at zlib's default level unless ``level``): the choice depends on the
    name only, never on the data. The shards use the defaults; benchmarks/points_diet.py the others."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED if name in stored else zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, member.getvalue(), compresslevel=level)
    return buffer.getvalue()


_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def decode_npz(data: bytes, source: str = "<npz>", max_bytes: int = MAX_MEMBER_BYTES) -> dict[str, np.ndarray]:
    """An .npz's arrays, refusing (ShardError naming ``source``) anything that would inflate beyond
    ``max_bytes`` before inflating it.

    zipfile never inflates a member beyond the size its header declares, so the declared sizes
    are checked first (their sum against ``max_bytes``), then each .npy header (shape and dtype)
    against its member's declared size: np.load allocates what the .npy header says before it
    reads a byte (an 18 MB deflated npz of zeros is a 4 GiB array). Only the codecs the writer
    uses are accepted: zipfile inflates bzip2 and lzma members without an output bound per read.
    """
    # Every central-directory entry starts with this signature, so its count bounds the entries
    # zipfile would build an object for (~300 bytes each) before any other check could run.
    entries = data.count(b"PK\x01\x02")
    if entries > MAX_NPZ_ARRAYS:
        raise ShardError(f"{source}: {entries} zip entries, more than the {MAX_NPZ_ARRAYS} an npz may hold "
                         f"(shards.MAX_NPZ_ARRAYS)")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            infos = archive.infolist()
            seen = set()
            for info in infos:
                if not info.filename.endswith(".npy"):
                    raise ShardError(f"{source}: zip member {info.filename!r} is not a .npy array")
                if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                    raise ShardError(f"{source}: zip member {info.filename!r} uses compression "
                                     f"{info.compress_type}; only stored and deflate are read")
                if info.filename in seen:
                    raise ShardError(f"{source}: zip member {info.filename!r} appears twice")
                seen.add(info.filename)
            declared = sum(info.file_size for info in infos)
            if declared > max_bytes:
                raise ShardError(f"{source}: its arrays inflate to {declared} bytes, more than the "
                                 f"{max_bytes} an npz may hold (shards.MAX_MEMBER_BYTES)")
            arrays = {}
            for info in infos:
                name = info.filename[:-len(".npy")]
                with archive.open(info) as fp:
                    version = np.lib.format.read_magic(fp)
                    if version not in _NPY_HEADERS:
                        raise ShardError(f"{source}: array {name!r} has .npy format {version}; the "
                                         f"writer uses 1.0 or 2.0")
                    shape, fortran, dtype = _NPY_HEADERS[version](fp)
                    if dtype.hasobject or any(d < 0 for d in shape):
                        raise ShardError(f"{source}: array {name!r} has dtype {dtype} and shape {shape}")
                    size = math.prod(shape) * dtype.itemsize
                    if fp.tell() + size != info.file_size:
                        raise ShardError(f"{source}: array {name!r} is {shape} {dtype} ({fp.tell() + size} bytes "
                                         f"with its header), its zip member holds {info.file_size}")
                    # The rest of the member is the array (what np.lib.format.read_array does for a
                    # stream, without parsing the header again); zipfile checks the CRC at its end.
                    array = np.frombuffer(bytearray(fp.read(size)), dtype)
                arrays[name] = array.reshape(shape[::-1]).T if fortran else array.reshape(shape)
            return arrays
    except (ShardError, MemoryError):
        raise
    except Exception as error:  # noqa: BLE001 - zipfile, zlib and numpy raise a dozen types on bad bytes
        raise ShardError(f"{source}: not a readable npz ({type(error).__name__}: {error})") from error


def decode_json(data: bytes, source: str = "<json>") -> object:
    """JSON bytes -> object; ShardError naming ``source`` for anything unreadable, too large or
    too deep. json's C decoder counts nesting against the recursion limit and raises
    RecursionError (a JSON nested 100,000 deep), which is a malformed member like any other."""
    if len(data) > MAX_JSON_BYTES:
        raise ShardError(f"{source}: {len(data)} bytes, more than the {MAX_JSON_BYTES} a JSON member may "
                         f"hold (shards.MAX_JSON_BYTES)")
    try:
        return json.loads(data)
    except RecursionError as error:
        raise ShardError(f"{source}: nested too deeply to parse ({error})") from error
    except ValueError as error:  # JSONDecodeError, UnicodeDecodeError, int too long
        raise ShardError(f"{source}: does not parse as JSON ({error})") from error


def check_exr_size(data: bytes, source: str = "<exr>", max_bytes: int = MAX_EXR_DECODED_BYTES) -> None:
    """Refuse (ShardError naming ``source``) an EXR whose data windows would decode to more than
    ``max_bytes`` at 4 bytes a channel, reading its header only: OpenEXR allocates every channel
    of the data window its header declares before it decodes a line. Deep images are refused
    (the schema has none)."""
    try:
        with OpenEXR.File(io.BytesIO(data), header_only=True) as exr:
            # (type, data window, channel count) per part, read while the file is open: a part's
            # header does not outlive it.
            parts = [(str(part.header.get("type", "")), part.header["dataWindow"], len(part.header["channels"]))
                     for part in exr.parts]
    except Exception as error:  # noqa: BLE001 - OpenEXR raises RuntimeError/OSError/ValueError/KeyError
        raise ExrError(f"{source}: not a readable EXR ({type(error).__name__}: {error})") from error
    total = 0
    for kind, ((x0, y0), (x1, y1)), channels in parts:
        if "deep" in kind.lower():
            raise ShardError(f"{source}: a deep EXR; examples are flat images")
        width, height = int(x1) - int(x0) + 1, int(y1) - int(y0) + 1
        total += max(width, 0) * max(height, 0) * channels * 4
    if total > max_bytes:
        raise ShardError(f"{source}: its data window decodes to {total} bytes, more than the {max_bytes} an "
                         f"example may (shards.MAX_EXR_DECODED_BYTES)")


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _matrix(value, shape: tuple[int, int]):
    """(array, None) or (None, what is wrong)."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError, OverflowError):
        return None, f"is not a {shape[0]}x{shape[1]} array of numbers"
    if array.shape != shape:
        return None, f"has shape {array.shape}, not {shape}"
    if not (np.abs(array) <= _FLOAT32_MAX).all():   # readers hold cameras in float32
        return None, "is not finite (NaN, inf, or beyond float32)"
    return array, None


def camera_problems(camera) -> list[str]:
    """What is wrong with an example's ``camera`` record (docs/format.md) as a reader uses it:
    K and cam_to_world finite, K with positive focal lengths and last row (0, 0, 1), cam_to_world
    rigid (rotation orthonormal with det +1 and last row (0, 0, 0, 1), within RIGID_TOLERANCE)."""
    if not isinstance(camera, dict):
        return ["camera is not an object"]
    problems = []
    K, wrong = _matrix(camera.get("K"), (3, 3))
    if wrong:
        problems.append(f"camera K {wrong}")
    else:
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            problems.append(f"camera K has focal lengths fx {K[0, 0]:g}, fy {K[1, 1]:g}; both must be > 0")
        if not np.array_equal(K[2], (0.0, 0.0, 1.0)):
            problems.append(f"camera K's last row is {K[2].tolist()}, not [0, 0, 1]")
    pose, wrong = _matrix(camera.get("cam_to_world"), (4, 4))
    if wrong:
        problems.append(f"camera cam_to_world {wrong}")
    else:
        rotation = pose[:3, :3]
        off = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
        det = float(np.linalg.det(rotation))
        if off > RIGID_TOLERANCE or det < 0:
            problems.append(f"camera cam_to_world is not rigid: its rotation part is {off:.3g} from orthonormal "
                            f"with det {det:.6g} (tolerance {RIGID_TOLERANCE:g}, det +1)")
        bottom = np.abs(pose[3] - (0.0, 0.0, 0.0, 1.0)).max()
        if bottom > RIGID_TOLERANCE:
            problems.append(f"camera cam_to_world's last row is {pose[3].tolist()}, not [0, 0, 0, 1]")
    return problems


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, 0, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_shard(path: Path, examples: dict[str, dict[str, bytes]]) -> tuple[str, int]:
    """Write {key: {ext: bytes}} atomically to ``path``; returns (sha256, size in bytes)."""
    path = Path(path)
    for key in examples:
        if "." in key or "/" in key:
            raise ValueError(f"example key {key!r} must not contain '.' or '/'")
    partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
    with open(partial, "wb") as f:
        # pax: a name over 100 bytes or not ASCII gets a pax record with its UTF-8 path (USTAR holds
        # neither); a short ASCII name gets no record, so those shards are byte for byte the USTAR
        # ones of earlier versions (tests/dataprep/format/test_shard_names.py).
        with tarfile.open(fileobj=f, mode="w", format=tarfile.PAX_FORMAT) as tar:
            for key in sorted(examples):
                for ext in sorted(examples[key]):
                    data = examples[key][ext]
                    tar.addfile(_tarinfo(f"{key}.{ext}", len(data)), io.BytesIO(data))
        f.flush()
        os.fsync(f.fileno())
        size = f.tell()
    digest = file_sha256(partial)  # of the bytes on disk, read back
    os.replace(partial, path)
    _fsync_dir(path.parent)
    return digest, size


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, data) -> None:
    path = Path(path)
    partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
    with open(partial, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, path)


def remove_partials(folder: Path, name: str) -> None:
    """Leftovers of an interrupted writer of ``name`` (any process)."""
    for leftover in Path(folder).glob(f".{name}.*.partial"):
        leftover.unlink(missing_ok=True)


class _HeaderReads:
    """The shard as tarfile sees it: its first ``end`` bytes, and no read longer than
    MAX_TAR_HEADER_BYTES. tarfile reads a PAX record or GNU long name in one allocation of the
    size its header claims; member data never goes through here (iter_members reads it after
    checking its size), so every read tarfile makes is header data."""

    def __init__(self, raw, end: int, path: Path):
        self.raw, self.end, self.path, self.name = raw, end, path, str(path)

    def read(self, size: int = -1) -> bytes:
        left = max(0, self.end - self.raw.tell())
        size = left if size is None or size < 0 else size
        if size > MAX_TAR_HEADER_BYTES:
            raise ShardError(f"{self.path}: a tar header at byte {self.raw.tell()} claims {size} bytes of header "
                             f"data (pax records or a long name), more than {MAX_TAR_HEADER_BYTES} "
                             f"(shards.MAX_TAR_HEADER_BYTES)")
        return self.raw.read(min(size, left))

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.raw.seek(offset, whence)

    def tell(self) -> int:
        return self.raw.tell()


def iter_members(path: Path, *, shard_bytes: int | None = None):
    """(key, {ext: bytes}) per example, in file order; ShardError names the file and member.

    Every member must be a regular (not sparse) file whose data lies inside the file, or inside
    its first ``shard_bytes`` bytes where the caller knows the shard's size (the manifest's), at
    most MAX_MEMBER_BYTES (MAX_JSON_BYTES for .json); what follows the last member must be the
    zero blocks that end a tar. A tar cut exactly at a member boundary reads as a shorter shard.
    """
    path = Path(path)
    try:
        raw = open(path, "rb")
    except OSError as error:
        raise ShardError(f"{path}: cannot open ({error.strerror or error})") from error
    with raw:
        end = os.fstat(raw.fileno()).st_size
        if shard_bytes is not None:
            end = min(end, int(shard_bytes))
        yield from _members(path, raw, end)


def _members(path: Path, raw, end: int):
    current, members = None, {}
    try:
        tar = tarfile.open(fileobj=_HeaderReads(raw, end, path), mode="r:")
    except (ShardError, MemoryError):
        raise
    except Exception as error:  # noqa: BLE001 - tarfile raises ValueError, IndexError, ... on crafted headers
        raise ShardError(f"{path}: not a readable tar ({type(error).__name__}: {error})") from error
    while True:
        try:
            info = tar.next()
        except (ShardError, MemoryError):
            raise
        except Exception as error:  # noqa: BLE001 - as above
            raise ShardError(f"{path}: truncated or corrupt tar after key {current!r} "
                             f"({type(error).__name__}: {error})") from error
        if info is None:
            break
        tar.members.clear()   # tarfile keeps every TarInfo it read; a reader needs none of them
        key = info.name.partition(".")[0]
        if key != current:  # the previous example is complete whatever this member holds
            if current is not None:
                yield current, members
            current, members = key, {}
        ext = _check_member(path, info, end)
        if ext in members:
            raise ShardError(f"{path}: member {info.name!r} appears twice")
        raw.seek(info.offset_data)
        data = raw.read(info.size)
        if len(data) != info.size:
            raise ShardError(f"{path}: member {info.name!r} is truncated")
        members[ext] = data
    _check_end(path, raw, tar.offset, end, current)
    if current is not None:
        yield current, members


def _check_member(path: Path, info: tarfile.TarInfo, end: int) -> str:
    """The member's extension, or ShardError: what iter_members refuses before reading its data."""
    name = info.name
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        raise ShardError(f"{path}: member {name!r}: its name is not UTF-8") from None
    if info.sparse is not None or info.type == tarfile.GNUTYPE_SPARSE:
        raise ShardError(f"{path}: member {name!r} is a sparse file ({info.size} bytes expanded); shards hold "
                         f"regular files only")
    if info.type not in (tarfile.REGTYPE, tarfile.AREGTYPE):
        raise ShardError(f"{path}: member {name!r} is not a regular file (tar type {info.type!r})")
    ext = name.partition(".")[2]
    if ext not in EXTENSIONS:
        raise ShardError(f"{path}: member {name!r} has an unknown extension")
    left = end - info.offset_data
    if info.size > left:
        raise ShardError(f"{path}: member {name!r} is truncated: its header says {info.size} bytes, the "
                         f"shard has {max(left, 0)} left")
    limit = MAX_JSON_BYTES if ext == "json" else MAX_MEMBER_BYTES
    if info.size > limit:
        raise ShardError(f"{path}: member {name!r} is {info.size} bytes, more than the {limit} a .{ext} member "
                         f"may hold (shards.{'MAX_JSON_BYTES' if ext == 'json' else 'MAX_MEMBER_BYTES'})")
    return ext


def _check_end(path: Path, raw, offset: int, end: int, current) -> None:
    """tarfile ends an archive quietly at the first header it cannot read (a bad checksum, a
    half block); only zero blocks may follow the last member of a shard."""
    raw.seek(offset)
    position = offset
    while position < end:
        block = raw.read(min(1 << 20, end - position))
        if not block:
            return
        if block.count(0) != len(block):
            first = position + next(i for i, b in enumerate(block) if b)
            raise ShardError(f"{path}: truncated or corrupt tar after key {current!r}: unreadable tar header "
                             f"at byte {offset} (non-zero data at byte {first} where the tar should end)")
        position += len(block)


@dataclass
class Example:
    key: str
    layers: dict[str, np.ndarray]   # schema layer name -> (H, W, C) float32, or (C, H, W) stored dtype if planar
    meta: dict
    points: dict[str, np.ndarray]
    planar: bool = False


def decode_members(path: Path, key: str, members: dict[str, bytes], *, planar: bool = False) -> Example:
    """One example from its members; ``planar``: layers as exr.decode_example(planar=True) gives them."""
    missing = [ext for ext in EXTENSIONS if ext not in members]
    if missing:
        raise ShardError(f"{path}: example {key!r} lacks {missing}")
    where = f"{path}:{key}"
    meta = decode_json(members["json"], where + ".json")
    if not isinstance(meta, dict):
        raise ShardError(f"{where}.json: not a JSON object")
    points = decode_npz(members["npz"], where + ".npz")
    check_exr_size(members["exr"], where + ".exr")
    return Example(key, decode_example(members["exr"], where + ".exr", planar=planar), meta, points, planar)


def read_shard(path: Path):
    """Decoded examples of one shard, in order."""
    for key, members in iter_members(path):
        yield decode_members(Path(path), key, members)
