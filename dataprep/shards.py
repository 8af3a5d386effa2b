"""WebDataset-compatible tar shards: deterministic, atomic writing and strict reading.

numpy + OpenEXR + the standard library only (the model reads shards through this module).

A shard is a plain POSIX tar. Each example contributes three members under one key without dots
(WebDataset splits a member name at its first dot into key and extension):
``<key>.exr`` (the layers, see schema.py), ``<key>.json`` (metadata) and ``<key>.npz`` (the
3D point samples). Members are written in key order with fixed mtime/uid/gid/mode, so the same
examples always give the same bytes. A shard is written to a hidden ``.<name>.<pid>.partial``
file, fsynced and renamed into place: a file under its final name is always complete.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .exr import decode_example

EXTENSIONS = ("exr", "json", "npz")
SHARD_PATTERN = "shard-{index:06d}.tar"


class ShardError(ValueError):
    """A shard that cannot be read as a dataset shard; names the file (and member) and the reason."""


def shard_name(index: int) -> str:
    return SHARD_PATTERN.format(index=index)


# Point arrays written uncompressed (ZIP_STORED) in the .npz: float32 positions and unit normals,
# whose mantissas are close to random, so deflate saved only 5-7% of their bytes and took two thirds
# of the encoding time. Measured on paper_512's points (benchmarks/points_diet.py, 2 cores): all
# deflated 32 / 29 ms and 693 / 702 kB per example (CesiumMan / synthetic person); these stored
# and the rest (albedo, labels, kinds: 3-400x smaller deflated) deflated 10 ms and 747 / 747 kB
# (+8% / +6%), and np.load decodes it in 2.4 ms instead of 6; everything stored 0.9 ms and
# 1,071 kB (+53%). np.load reads either kind of member.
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


def decode_npz(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}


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
        with tarfile.open(fileobj=f, mode="w", format=tarfile.USTAR_FORMAT) as tar:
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


def iter_members(path: Path):
    """(key, {ext: bytes}) per example, in file order; ShardError names the file and member."""
    path = Path(path)
    try:
        tar = tarfile.open(path, mode="r:")
    except (OSError, tarfile.TarError) as error:
        raise ShardError(f"{path}: not a readable tar ({error})") from error
    current, members = None, {}
    try:
        with tar:
            for info in tar:
                if not info.isfile():
                    raise ShardError(f"{path}: member {info.name!r} is not a regular file")
                key, _, ext = info.name.partition(".")
                if ext not in EXTENSIONS:
                    raise ShardError(f"{path}: member {info.name!r} has an unknown extension")
                if key != current:
                    if current is not None:
                        yield current, members
                    current, members = key, {}
                data = tar.extractfile(info).read()
                if len(data) != info.size:
                    raise ShardError(f"{path}: member {info.name!r} is truncated")
                members[ext] = data
    except (OSError, tarfile.TarError, EOFError) as error:
        raise ShardError(f"{path}: truncated or corrupt tar after key {current!r} ({error})") from error
    if current is not None:
        yield current, members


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
    try:
        meta = json.loads(members["json"])
        points = decode_npz(members["npz"])
    except (ValueError, OSError, zipfile.BadZipFile) as error:
        raise ShardError(f"{where}: unreadable metadata or points ({error})") from error
    return Example(key, decode_example(members["exr"], where + ".exr", planar=planar), meta, points, planar)


def read_shard(path: Path):
    """Decoded examples of one shard, in order."""
    for key, members in iter_members(path):
        yield decode_members(Path(path), key, members)
