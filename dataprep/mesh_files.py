"""Integrity of a mesh file before trimesh reads it: truncated and malformed files are errors.

trimesh reads what it can: an OBJ cut in the middle of a face record, or a binary PLY or GLB cut
short by an interrupted copy, loads as a partial mesh without a word. These checks read only the
file's own structure (OBJ records, the PLY header's counts, the GLB header and chunk lengths, a .gltf's buffers)
and raise a ScanError naming the file, the line or byte count, and the reason. Written by hand
because the readers the project uses do not refuse such files (trimesh 4 loaded the cut files of
tests/test_mesh_files.py as partial meshes when this was written).
"""
from __future__ import annotations

import base64
import json
import re
import struct
from pathlib import Path
from urllib.parse import unquote

from .scan import ScanError

PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
             "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
OBJ_FIELDS = {"v": 3, "vt": 1, "vn": 3}     # numeric fields a record needs at least
# A face corner: "v", "v/vt", "v/vt/vn" or "v//vn" (1-based, negative = relative).
OBJ_CORNER = re.compile(r"(-?\d+)(?:/(-?\d+)(?:/(-?\d+))?|//(-?\d+))?")
GLB_JSON = 0x4E4F534A                        # chunk type of a GLB's JSON chunk


def glb_document(data: bytes) -> dict:
    """The JSON document of a GLB's first chunk (ValueError or struct.error if it has none)."""
    json_length, json_type = struct.unpack_from("<II", data, 12)
    if json_type != GLB_JSON or 20 + json_length > len(data):
        raise ValueError("the JSON chunk does not fit the file")
    return json.loads(data[20:20 + json_length])


def check_mesh_file(path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix == ".obj":
        check_obj(path)
    elif suffix == ".ply":
        check_ply(path)
    elif suffix == ".glb":
        check_glb(path)
    elif suffix == ".gltf":
        check_gltf(path)


def _numbers(fields: list[str]) -> bool:
    try:
        [float(f) for f in fields]
    except ValueError:
        return False
    return True


def _corner(ref: str) -> tuple[int, int | None, int | None] | None:
    """(v, vt, vn) of one face corner, None where the corner omits it; None if malformed."""
    match = OBJ_CORNER.fullmatch(ref)
    if match is None:
        return None
    v, vt, vn, vn_only = match.groups()
    return int(v), (int(vt) if vt else None), (int(vn or vn_only) if (vn or vn_only) else None)


def check_obj(path: Path) -> None:
    """Every v / vt / vn record has its numbers, every face at least three well-formed vertex
    references ("i", "i/j", "i//k" or "i/j/k", integers) within the counts of the file."""
    counts = {"v": 0, "vt": 0, "vn": 0}
    largest = []    # (line number, largest |index| of v, vt, vn among the face's corners, or None)
    with open(path, encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, 1):
            fields = line.split("#", 1)[0].split()
            if not fields:
                continue
            kind, values = fields[0], fields[1:]
            if kind in OBJ_FIELDS:
                if len(values) < OBJ_FIELDS[kind] or not _numbers(values[:4]):
                    raise ScanError(path, f"line {number}: {kind!r} record needs {OBJ_FIELDS[kind]} numbers, "
                                          f"got {' '.join(values)!r}")
                counts[kind] += 1
            elif kind == "f":
                if len(values) < 3:
                    raise ScanError(path, f"line {number}: face with {len(values)} vertices (a cut-off record?)")
                corners = [_corner(ref) for ref in values]
                for ref, corner in zip(values, corners):
                    if corner is None:
                        raise ScanError(path, f"line {number}: malformed face vertex {ref!r} (a cut-off record?)")
                given = [[abs(c[k]) for c in corners if c[k] is not None] for k in range(3)]
                largest.append((number, *(max(ix) if ix else None for ix in given)))
    for number, *indices in largest:
        for index, kind in zip(indices, ("v", "vt", "vn")):
            if index is not None and not 1 <= index <= counts[kind]:
                raise ScanError(path, f"line {number}: face refers to {kind} {index}, the file has {counts[kind]}")


def check_ply(path: Path) -> None:
    """The body is at least as long as the header's element counts need (binary: bytes, with three
    indices per face as the minimum of a list; ascii: lines)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ScanError(path, "not a PLY file (no 'ply' magic or no end_header)")
    body = data.index(b"\n", end) + 1
    header = data[:body].decode("ascii", errors="replace").splitlines()
    fmt, elements = None, []       # [(name, count, [(kind, size or (count size, item size))])]
    for line in header:
        words = line.split()
        if words[:1] == ["format"] and len(words) >= 2:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[:1] == ["property"] and elements:
            if words[1] == "list" and len(words) == 5:
                elements[-1][2].append(("list", (PLY_SIZES.get(words[2], 0), PLY_SIZES.get(words[3], 0))))
            elif len(words) == 3:
                elements[-1][2].append(("scalar", PLY_SIZES.get(words[1], 0)))
    if fmt == "ascii":
        lines = [line for line in data[body:].splitlines() if line.strip()]
        needed = sum(count for _, count, _ in elements)
        if len(lines) < needed:
            raise ScanError(path, f"truncated: {len(lines)} data lines, the header declares {needed} records")
        return
    needed = 0
    for name, count, properties in elements:
        record = 0
        for kind, size in properties:
            if kind == "scalar":
                record += size
            else:   # a list: its count, then at least 3 items for a face's indices
                record += size[0] + (3 * size[1] if name == "face" else 0)
        needed += count * record
    if len(data) - body < needed:
        raise ScanError(path, f"truncated: {len(data) - body} bytes after the header, its element counts "
                              f"need at least {needed}")


def check_glb(path: Path) -> None:
    """The GLB header's length is the file's, the chunks fit, and every bufferView lies inside the
    binary chunk (glTF 2.0, "GLB File Format Specification")."""
    data = path.read_bytes()
    if len(data) < 20 or data[:4] != b"glTF":
        raise ScanError(path, "not a GLB file (no 'glTF' magic)")
    _, length = struct.unpack_from("<II", data, 4)
    if length != len(data):
        raise ScanError(path, f"truncated: {len(data)} bytes, the GLB header says {length}")
    try:
        document = glb_document(data)
    except ValueError as err:
        raise ScanError(path, f"malformed GLB: {err}") from None
    offset, binary = 20 + struct.unpack_from("<I", data, 12)[0], 0
    if offset + 8 <= len(data):
        binary, _ = struct.unpack_from("<II", data, offset)
        if offset + 8 + binary > len(data):
            raise ScanError(path, "truncated: the binary chunk is longer than the file")
    sizes = [binary if "uri" not in buffer else _uri_size(path, k, buffer)
             for k, buffer in enumerate(document.get("buffers", []))]
    _check_buffer_views(path, document, sizes)


def check_gltf(path: Path) -> None:
    """A .gltf is whole JSON, every buffer (a file beside it or a data: URI) holds its byteLength,
    and every bufferView lies inside its buffer."""
    try:
        document = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as err:
        raise ScanError(path, f"malformed glTF: not JSON ({err}; a cut-off file?)") from None
    sizes = [_uri_size(path, k, buffer) for k, buffer in enumerate(document.get("buffers", []))]
    _check_buffer_views(path, document, sizes)


def _uri_size(path: Path, k: int, buffer: dict) -> int:
    """The bytes a buffer's uri really holds, checked against its byteLength."""
    uri, declared = buffer.get("uri", ""), buffer.get("byteLength", 0)
    if uri.startswith("data:"):
        try:
            size = len(base64.b64decode(uri.split(",", 1)[1], validate=True))
        except (IndexError, ValueError):
            raise ScanError(path, f"buffer {k}: malformed data: URI") from None
        where = "its data: URI"
    else:
        target = path.parent / unquote(uri)
        if not target.is_file():
            raise ScanError(target, f"buffer {k} of {path.name} not found")
        size, where = target.stat().st_size, target.name
    if size < declared:
        raise ScanError(path, f"truncated: buffer {k} ({where}) holds {size} bytes, its byteLength says {declared}")
    return declared


def _check_buffer_views(path: Path, document: dict, sizes: list[int]) -> None:
    for k, view in enumerate(document.get("bufferViews", [])):
        index = view.get("buffer", 0)
        available = sizes[index] if index < len(sizes) else 0
        end = view.get("byteOffset", 0) + view.get("byteLength", 0)
        if end > available:
            raise ScanError(path, f"truncated: bufferView {k} ends at byte {end} of a {available}-byte buffer")
