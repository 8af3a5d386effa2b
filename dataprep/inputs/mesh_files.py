"""Integrity of a mesh file before trimesh reads it: truncated and malformed files are errors.

trimesh reads what it can: an OBJ cut in the middle of a face record, or a binary PLY or GLB cut
short by an interrupted copy, loads as a partial mesh without a word. These checks read only the
file's own structure (OBJ records, the PLY header's counts, the GLB header and chunk lengths, a .gltf's buffers)
and raise a ScanError naming the file, the line or byte count, and the reason. Written by hand
because the readers the project uses do not refuse such files (trimesh 4 loaded the cut files of
tests/dataprep/inputs/test_mesh_files.py as partial meshes when this was written).

Every count a file declares is bounded by the bytes that back it before any reader allocates
from it (a 680-byte GLB whose POSITION accessor claimed 1e9 vertices and had no bufferView became
a 24 GB ``np.zeros`` and an OOM-killed worker):

- OBJ declares no counts: readers allocate per record read, so memory follows the file's size,
  and `check_obj` refuses faces that refer past the records there are.
- PLY: the header's element counts against the body's bytes (binary) or lines (ascii).
- glTF/GLB (`check_accessors`): an accessor with a bufferView must fit in it (byteOffset, stride,
  component size and count); a sparse accessor's indices and values must fit in theirs. An
  accessor without a bufferView (zeros by glTF 2.0) has no bytes of its own: as an attribute or
  morph target of a primitive it may not claim more elements than that primitive's largest
  byte-backed attribute (glTF 2.0 requires every attribute of a primitive to have the same
  count), as the bufferView-less accessor of a Draco-compressed primitive at most DRACO_ELEMENTS_PER_BYTE per
  byte of the compressed stream, and anywhere else at most MAX_UNBACKED_COUNT elements.
"""
from __future__ import annotations

import base64
import json
import re
import struct
from pathlib import Path
from urllib.parse import unquote

from dataprep.inputs.scan import ScanError

PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
             "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
OBJ_FIELDS = {"v": 3, "vt": 1, "vn": 3}     # numeric fields a record needs at least
# A face corner: "v", "v/vt", "v/vt/vn" or "v//vn" (1-based, negative = relative).
OBJ_CORNER = re.compile(r"(-?\d+)(?:/(-?\d+)(?:/(-?\d+))?|//(-?\d+))?")
GLB_JSON = 0x4E4F534A                        # chunk type of a GLB's JSON chunk
COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
TYPE_SHAPES = {"SCALAR": (1, 1), "VEC2": (2, 1), "VEC3": (3, 1), "VEC4": (4, 1),
               "MAT2": (2, 2), "MAT3": (3, 3), "MAT4": (4, 4)}       # (rows, columns)
SPARSE_INDEX_TYPES = (5121, 5123, 5125)
# A bufferView-less accessor that no byte-backed attribute bounds (an inverseBindMatrices or
# animation accessor of zeros): more elements than any real rig or clip holds.
MAX_UNBACKED_COUNT = 1 << 20
# Draco's edgebreaker stores connectivity in ~2 bits per triangle and quantised positions in about
# a byte per vertex: 64 elements per compressed byte is far above what a real stream decodes to.
DRACO_ELEMENTS_PER_BYTE = 64


def glb_document(data: bytes) -> dict:
    """The JSON document of a GLB's first chunk (ValueError or struct.error if it has none)."""
    json_length, json_type = struct.unpack_from("<II", data, 12)
    if json_type != GLB_JSON or 20 + json_length > len(data):
        raise ValueError("the JSON chunk does not fit the file")
    return json.loads(data[20:20 + json_length])


def check_mesh_file(path: Path) -> list[str]:
    """ScanError for a truncated or malformed file; else the notes on what was accepted as it is."""
    suffix = path.suffix.lower()
    if suffix == ".obj":
        return check_obj(path)
    if suffix == ".ply":
        check_ply(path)
    elif suffix == ".glb":
        check_glb(path)
    elif suffix == ".gltf":
        check_gltf(path)
    return []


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


def check_obj(path: Path) -> list[str]:
    """Every v / vt / vn record has its numbers, every face at least three well-formed vertex
    references ("i", "i/j", "i//k" or "i/j/k", integers) within the counts of the file.

    One exporter habit is accepted with a note: faces that refer to normals in a file with no
    ``vn`` record at all (the SMPL template writes ``f v/vt/vn`` and no normals). Normals are
    recomputed from the geometry whatever a file holds (dataprep.inputs.normals), so the
    references are ignored; trimesh reads such a file the same way."""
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
    notes = []
    dangling_normals = [number for number, _, _, vn in largest if vn is not None] if counts["vn"] == 0 else []
    if dangling_normals:
        notes.append(f"{len(dangling_normals)} faces refer to normals (first at line {dangling_normals[0]}) but the "
                     f"file has no vn record: the references are ignored, normals are computed from the geometry")
    for number, *indices in largest:
        for index, kind in zip(indices, ("v", "vt", "vn")):
            if kind == "vn" and dangling_normals:
                continue
            if index is not None and not 1 <= index <= counts[kind]:
                raise ScanError(path, f"line {number}: face refers to {kind} {index}, the file has {counts[kind]}")
    return notes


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
            if not words[2].isdigit():
                raise ScanError(path, f"PLY header: element {words[1]} count {words[2]!r} is not a whole number")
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
    check_accessors(path, document)


def check_gltf(path: Path) -> None:
    """A .gltf is whole JSON, every buffer (a file beside it or a data: URI) holds its byteLength,
    and every bufferView lies inside its buffer."""
    try:
        document = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as err:
        raise ScanError(path, f"malformed glTF: not JSON ({err}; a cut-off file?)") from None
    if not isinstance(document, dict):
        raise ScanError(path, "malformed glTF: the JSON is not an object")
    sizes = [_uri_size(path, k, buffer) for k, buffer in enumerate(document.get("buffers", []))]
    _check_buffer_views(path, document, sizes)
    check_accessors(path, document)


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


def _integer(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _element_bytes(path: Path, k: int, accessor: dict) -> int:
    """Bytes of one element of accessor `k`; matrix columns start on 4-byte boundaries (glTF 2.0,
    "Data Alignment")."""
    component, shape = COMPONENT_BYTES.get(accessor.get("componentType")), TYPE_SHAPES.get(accessor.get("type"))
    if component is None or shape is None:
        raise ScanError(path, f"accessor {k}: componentType {accessor.get('componentType')!r} / type "
                              f"{accessor.get('type')!r} is not one of glTF 2.0's")
    rows, columns = shape
    column = rows * component if columns == 1 else -(-rows * component // 4) * 4
    return column * columns


def _view_fits(path: Path, views: list, what: str, view_index, offset, count: int, element: int,
               strided: bool = True) -> None:
    """`count` elements of `element` bytes at `offset` of bufferView `view_index` (its byteStride
    where `strided`) lie inside it."""
    if not _integer(view_index) or view_index >= len(views):
        raise ScanError(path, f"{what}: bufferView {view_index!r} out of range (the file has {len(views)})")
    view = views[view_index]
    offset = offset if offset is not None else 0
    length, stride = view.get("byteLength", 0), (view.get("byteStride") if strided else None) or element
    if not (_integer(offset) and _integer(length) and _integer(stride)):
        raise ScanError(path, f"{what}: byteOffset / byteLength / byteStride of bufferView {view_index} "
                              "are not whole numbers")
    need = offset + (count - 1) * stride + element if count else 0
    if need > length:
        raise ScanError(path, f"{what}: {count} elements need {need} bytes of bufferView {view_index}, "
                              f"which holds {length}")


def check_accessors(path: Path, document: dict) -> None:
    """Every accessor's count is backed by bytes (see the module docstring); ScanError naming the
    accessor otherwise. Reads only the JSON: the bufferViews are checked against their buffers by
    `_check_buffer_views`."""
    accessors, views = document.get("accessors", []), document.get("bufferViews", [])
    if not isinstance(accessors, list) or not isinstance(views, list):
        raise ScanError(path, "malformed glTF: accessors and bufferViews must be lists")
    for k, accessor in enumerate(accessors):
        count = accessor.get("count") if isinstance(accessor, dict) else None
        if not _integer(count):
            raise ScanError(path, f"accessor {k}: count {count!r} is not a whole number")
        element = _element_bytes(path, k, accessor)
        if "bufferView" in accessor:
            _view_fits(path, views, f"accessor {k}", accessor["bufferView"], accessor.get("byteOffset"),
                       count, element)
        sparse = accessor.get("sparse")
        if sparse is not None:
            n = sparse.get("count") if isinstance(sparse, dict) else None
            if not _integer(n) or not 1 <= n <= count:
                raise ScanError(path, f"accessor {k} is sparse with count {n!r}, not in [1, {count}] (its count)")
            indices, values = sparse.get("indices"), sparse.get("values")
            if not isinstance(indices, dict) or not isinstance(values, dict):
                raise ScanError(path, f"accessor {k} is sparse without its indices and values")
            if indices.get("componentType") not in SPARSE_INDEX_TYPES:
                raise ScanError(path, f"accessor {k} is sparse and its indices' componentType "
                                      f"{indices.get('componentType')!r} is not an unsigned integer type")
            _view_fits(path, views, f"accessor {k} is sparse: its indices", indices.get("bufferView"),
                       indices.get("byteOffset"), n, COMPONENT_BYTES[indices["componentType"]], strided=False)
            _view_fits(path, views, f"accessor {k} is sparse: its values", values.get("bufferView"),
                       values.get("byteOffset"), n, element, strided=False)
    bounds = _unbacked_bounds(path, document, accessors, views)
    for k, accessor in enumerate(accessors):
        if "bufferView" not in accessor:
            bound, why = bounds.get(k, (MAX_UNBACKED_COUNT, f"the {MAX_UNBACKED_COUNT} allowed where no byte-backed "
                                                            "attribute of a mesh primitive bounds it"))
            if accessor["count"] > bound:
                raise ScanError(path, f"accessor {k} has no bufferView (no bytes of its own) and declares "
                                      f"{accessor['count']} elements, more than {why}")


def _unbacked_bounds(path: Path, document: dict, accessors: list, views: list) -> dict[int, tuple[int, str]]:
    """accessor index -> (the most elements it may claim without a bufferView, why), for the
    accessors that mesh primitives use."""
    bounds: dict[int, tuple[int, str]] = {}

    def allow(k, bound: int, why: str) -> None:
        if _integer(k) and k < len(accessors) and bound > bounds.get(k, (-1, ""))[0]:
            bounds[k] = (bound, why)

    for m, mesh in enumerate(document.get("meshes", []) if isinstance(document.get("meshes"), list) else []):
        for p, primitive in enumerate(mesh.get("primitives", []) if isinstance(mesh, dict) else []):
            if not isinstance(primitive, dict):
                continue
            targets = [t for t in primitive.get("targets", []) if isinstance(t, dict)]
            attributes = [a for group in (primitive.get("attributes", {}), *targets) if isinstance(group, dict)
                          for a in group.values() if _integer(a) and a < len(accessors)]
            draco = primitive.get("extensions", {}).get("KHR_draco_mesh_compression")
            where = f"mesh {m} primitive {p}"
            if isinstance(draco, dict) and _integer(draco.get("bufferView")) and draco["bufferView"] < len(views):
                stream = views[draco["bufferView"]].get("byteLength", 0)
                bound = DRACO_ELEMENTS_PER_BYTE * stream if _integer(stream) else 0
                for k in [*attributes, primitive.get("indices")]:
                    allow(k, bound, f"{DRACO_ELEMENTS_PER_BYTE} per byte of the {stream}-byte Draco stream of {where}")
                continue
            backed = [accessors[a]["count"] for a in attributes if "bufferView" in accessors[a]]
            if backed:
                for k in attributes:
                    allow(k, max(backed), f"the {max(backed)} of the byte-backed attributes of {where}")
    return bounds
