"""Truncated and malformed mesh files are ScanErrors naming the file, the line or size and the
reason (issue 14, item 4), while whole files, including the real third-party assets, load as before.
Each cut file is checked to load in trimesh as a partial mesh (the silent failure being fixed)."""
from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import pytest
import trimesh
from PIL import Image

from conftest import ASSETS as SHARED_ASSETS
from dataprep.inputs.mesh_files import check_mesh_file
from dataprep.inputs.scan import ScanError
from dataprep.inputs.scans import load_scan_path


ASSETS = SHARED_ASSETS / "scans"


def ball(subdivisions: int = 3) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.8)
    mesh.apply_translation((0, 0.9, 0))
    mesh.visual.vertex_colors = (200, 150, 100, 255)
    return mesh


def obj_text(mesh: trimesh.Trimesh) -> str:
    """Vertex colours after each position, UVs, and faces in the textured "v/vt" form."""
    lines = [f"v {x:.6f} {y:.6f} {z:.6f} 0.8 0.6 0.4" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.4f} {v:.4f}" for u, v in mesh.vertices[:, :2] * 0.5 + 0.5]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


def scan_folder(tmp_path: Path, name: str, data: bytes) -> Path:
    folder = tmp_path / name.replace(".", "_")
    folder.mkdir()
    (folder / name).write_bytes(data)
    return folder


def test_whole_files_pass_and_load(tmp_path):
    mesh = ball()
    good = {"ball.obj": obj_text(mesh).encode(), "ball.ply": trimesh.exchange.ply.export_ply(mesh),
            "ascii.ply": trimesh.exchange.ply.export_ply(mesh, encoding="ascii"),
            "ball.glb": trimesh.Scene(mesh).export(file_type="glb")}
    for name, data in good.items():
        scan = load_scan_path(scan_folder(tmp_path, name, data))
        assert len(scan.faces) == len(mesh.faces), name


@pytest.mark.parametrize("relative", ["spot/spot_triangulated.obj", "CesiumMan/CesiumMan.glb"])
def test_real_assets_pass(relative):
    if not (ASSETS / relative).is_file():
        pytest.skip(f"shared assets not found at {ASSETS}")
    check_mesh_file(ASSETS / relative)


def test_an_obj_cut_inside_a_face_record(tmp_path):
    """The measured case: 20% of the faces missing, the last line `f a/a b/` without a newline."""
    text = obj_text(ball())
    cut = text[: text.index("\nf ", int(len(text) * 0.85)) + 1]
    last = cut.splitlines()[-1]                                    # a complete face record ...
    cut += "f " + " ".join(last.split()[1:2]) + " " + last.split()[2].split("/")[0] + "/"   # ... then a cut one
    folder = scan_folder(tmp_path, "cut.obj", cut.encode())
    assert len(trimesh.load(folder / "cut.obj", force="mesh").faces) > 0      # trimesh reads a partial mesh
    with pytest.raises(ScanError, match=r"cut\.obj: line \d+: (face with 2 vertices|malformed face vertex)"):
        load_scan_path(folder)


@pytest.mark.parametrize("bad_line, reason", [
    ("v 0.1 0.2", r"'v' record needs 3 numbers"),
    ("v 0.1 zero 0.3", r"'v' record needs 3 numbers"),
    ("f 1 2", r"face with 2 vertices"),
    ("f 1/a 2/2 3/3", r"malformed face vertex '1/a'"),
    ("f 1/1 2/2 99999/1", r"face refers to v 99999, the file has 642"),
    ("f 1/1 2/2 3/900", r"face refers to vt 900, the file has 642"),
])
def test_malformed_obj_records_name_the_line(tmp_path, bad_line, reason):
    lines = obj_text(ball()).splitlines()
    lines.insert(700, bad_line)
    path = tmp_path / "bad.obj"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ScanError, match=rf"bad\.obj: line {701}: {reason}"):
        check_mesh_file(path)


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_a_ply_cut_short(tmp_path, encoding):
    data = trimesh.exchange.ply.export_ply(ball(), encoding=encoding)
    folder = scan_folder(tmp_path, "cut.ply", data[: int(len(data) * 0.8)])
    with pytest.raises(ScanError, match=r"cut\.ply: truncated: "):
        load_scan_path(folder)


def test_a_glb_cut_short_and_one_whose_views_overrun(tmp_path):
    data = trimesh.Scene(ball()).export(file_type="glb")
    with pytest.raises(ScanError, match=rf"cut\.glb: truncated: {int(len(data) * 0.8)} bytes, the GLB header says {len(data)}"):
        load_scan_path(scan_folder(tmp_path, "cut.glb", data[: int(len(data) * 0.8)]))
    # A consistent header around a short binary chunk: every length rewritten, the views still point past it.
    json_length = struct.unpack_from("<I", data, 12)[0]
    document, binary = data[20:20 + json_length], data[28 + json_length:]
    short = binary[: len(binary) // 2]
    body = struct.pack("<II", json_length, 0x4E4F534A) + document + struct.pack("<II", len(short), 0x004E4942) + short
    overrun = struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body
    path = tmp_path / "overrun.glb"
    path.write_bytes(overrun)
    assert json.loads(document)["bufferViews"]
    with pytest.raises(ScanError, match=r"overrun\.glb: truncated: bufferView \d+ ends at byte \d+ of a \d+-byte buffer"):
        check_mesh_file(path)


def test_a_copy_of_a_real_asset_cut_short(tmp_path):
    source = ASSETS / "CesiumMan" / "CesiumMan.glb"
    if not source.is_file():
        pytest.skip(f"shared assets not found at {ASSETS}")
    data = source.read_bytes()
    (tmp_path / "CesiumMan").mkdir()
    (tmp_path / "CesiumMan" / "CesiumMan.glb").write_bytes(data[: len(data) - 4096])
    shutil.copy(source, tmp_path / "whole.glb")
    check_mesh_file(tmp_path / "whole.glb")
    with pytest.raises(ScanError, match=r"CesiumMan\.glb: truncated"):
        load_scan_path(tmp_path / "CesiumMan")


def test_a_gltf_with_a_cut_or_missing_external_buffer(tmp_path):
    files = trimesh.Scene(ball()).export(file_type="gltf")      # model.gltf + gltf_buffer_k.bin
    folder = tmp_path / "ball"
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(data)
    assert len(load_scan_path(folder).faces) == len(ball().faces)    # whole: loads
    first = json.loads(files["model.gltf"])["buffers"][0]["uri"]
    (folder / first).write_bytes(files[first][: len(files[first]) // 2])
    # trimesh fails on it with a bare AssertionError; the check names the buffer and the sizes.
    with pytest.raises(ScanError, match=rf"model\.gltf: truncated: buffer 0 \({first}\) holds \d+ bytes, "
                                        rf"its byteLength says {len(files[first])}"):
        load_scan_path(folder)
    (folder / first).unlink()
    with pytest.raises(ScanError, match=rf"{first}: buffer 0 of model\.gltf not found"):
        load_scan_path(folder)
    (folder / first).write_bytes(files[first])
    (folder / "model.gltf").write_bytes(files["model.gltf"][:-40])
    with pytest.raises(ScanError, match=r"model\.gltf: malformed glTF: not JSON"):
        load_scan_path(folder)


# ---------------------------------------------------------------- counts bounded by bytes (issue 23, item 4)

def _glb(document: dict, blob: bytes = b"") -> bytes:
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    if blob:
        chunks += struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


def _triangle(extra_accessors=(), position=None) -> tuple[dict, bytes]:
    """One byte-backed triangle (3 float32 positions, 3 uint16 indices) plus `extra_accessors`;
    `position` replaces the POSITION accessor."""
    positions = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)
    blob = positions + struct.pack("<3H", 0, 1, 2) + b"\0\0"
    accessors = [position or {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"},
                 {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"}, *extra_accessors]
    document = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
                "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
                "buffers": [{"byteLength": len(blob)}],
                "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                                {"buffer": 0, "byteOffset": 36, "byteLength": 6}],
                "accessors": accessors}
    return document, blob


def _refused_quickly(path: Path, match: str) -> None:
    """Loading `path` is a ScanError matching `match` in well under a second, allocating < 8 MB."""
    import time
    import tracemalloc

    tracemalloc.start()
    start = time.perf_counter()
    try:
        with pytest.raises(ScanError, match=match):
            load_scan_path(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - start < 0.5
    assert peak < 8 << 20, f"{peak / 2**20:.1f} MiB allocated"


def test_the_680_byte_glb_claiming_1e9_positions_without_a_buffer_view(tmp_path):
    document, _ = _triangle()
    # The hostile file of the issue: POSITION has no bufferView (zeros by glTF 2.0) and 1e9 elements.
    document["accessors"] = [{"componentType": 5126, "count": 10 ** 9, "type": "VEC3"}]
    document["meshes"][0]["primitives"][0].pop("indices")
    document.pop("buffers"), document.pop("bufferViews")
    data = _glb(document)
    assert len(data) < 1024
    path = scan_folder(tmp_path, "claim.glb", data) / "claim.glb"
    _refused_quickly(path, r"claim\.glb.*accessor 0 has no bufferView.*1000000000 elements")
    # trimesh itself would try: the check runs before it.
    with pytest.raises(ScanError, match="accessor 0"):
        check_mesh_file(path)


def test_a_buffer_view_less_attribute_is_bounded_by_its_primitives_byte_backed_ones(tmp_path):
    # A COLOR_0 of zeros (no bufferView) beside 3 byte-backed positions: 3 is fine, 1e8 is not.
    colour = {"componentType": 5126, "count": 3, "type": "VEC4"}
    document, blob = _triangle([colour])
    document["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"] = 2
    check_mesh_file(scan_folder(tmp_path, "ok.glb", _glb(document, blob)) / "ok.glb")
    colour["count"] = 10 ** 8
    path = scan_folder(tmp_path, "colour.glb", _glb(document, blob)) / "colour.glb"
    _refused_quickly(path, r"accessor 2 has no bufferView.*100000000 elements, more than the 3 of the "
                           r"byte-backed attributes of mesh 0 primitive 0")


def test_a_sparse_accessor_claiming_a_huge_count(tmp_path):
    # Sparse on a bufferView-less base: one substituted element (index and value byte-backed), but
    # the accessor claims 1e9 elements, all of which a reader would allocate.
    document, blob = _triangle()
    blob += struct.pack("<I", 0) + struct.pack("<3f", 0, 0, 1)
    document["buffers"][0]["byteLength"] = len(blob)
    document["bufferViews"] += [{"buffer": 0, "byteOffset": 44, "byteLength": 4},
                                {"buffer": 0, "byteOffset": 48, "byteLength": 12}]
    document["accessors"][0] = {"componentType": 5126, "count": 10 ** 9, "type": "VEC3",
                                "sparse": {"count": 1, "indices": {"bufferView": 2, "componentType": 5125},
                                           "values": {"bufferView": 3}}}
    path = scan_folder(tmp_path, "sparse.glb", _glb(document, blob)) / "sparse.glb"
    _refused_quickly(path, r"sparse\.glb.*accessor 0 has no bufferView.*1000000000 elements")
    # A sparse count beyond the accessor's, and values that do not fit their bufferView.
    document["accessors"][0]["count"] = 3
    document["accessors"][0]["sparse"]["count"] = 2
    path = scan_folder(tmp_path, "sparse2.glb", _glb(document, blob)) / "sparse2.glb"
    _refused_quickly(path, r"accessor 0 is sparse: its indices: 2 elements need 8 bytes of bufferView 2, which holds 4")


def test_a_huge_count_on_a_short_buffer_view(tmp_path):
    document, blob = _triangle(position={"bufferView": 0, "componentType": 5126, "count": 10 ** 9, "type": "VEC3"})
    path = scan_folder(tmp_path, "short.glb", _glb(document, blob)) / "short.glb"
    _refused_quickly(path, r"short\.glb.*accessor 0: 1000000000 elements need 12000000000 bytes of bufferView 0, "
                           r"which holds 36")
    # The same through a byteStride, and in a .gltf with an external buffer.
    document["accessors"][0]["count"] = 4
    document["bufferViews"][0]["byteStride"] = 12
    folder = tmp_path / "strided"
    folder.mkdir()
    (folder / "strided.bin").write_bytes(blob)
    document["buffers"][0]["uri"] = "strided.bin"
    (folder / "strided.gltf").write_text(json.dumps(document))
    _refused_quickly(folder / "strided.gltf", r"accessor 0: 4 elements need 48 bytes of bufferView 0, which holds 36")


def test_counts_that_are_not_whole_numbers_are_refused(tmp_path):
    document, blob = _triangle()
    document["accessors"][1]["count"] = -3
    path = scan_folder(tmp_path, "negative.glb", _glb(document, blob)) / "negative.glb"
    _refused_quickly(path, r"accessor 1: count -3 is not a whole number")
    ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 1e9\nproperty float x\nend_header\n"
    path = scan_folder(tmp_path, "count.ply", ply) / "count.ply"
    _refused_quickly(path, r"count\.ply.*element vertex count '1e9' is not a whole number")


def test_an_obj_allocates_from_no_declared_count(tmp_path):
    # OBJ has no counts; a face naming vertex 1e9 is refused against the records the file holds.
    path = scan_folder(tmp_path, "far.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 1000000000\n") / "far.obj"
    _refused_quickly(path, r"far\.obj.*line 4: face refers to v 1000000000, the file has 3")


def smpl_style_obj(mesh: trimesh.Trimesh, normals: bool) -> str:
    """Faces written "f v/vt/vn", as the SMPL UV template does; with ``normals`` False the file
    has no vn record at all (the template's habit), else one normal per vertex."""
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.4f} {v:.4f}" for u, v in mesh.vertices[:, :2] * 0.5 + 0.5]
    if normals:
        lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertex_normals]
    lines += [f"f {a + 1}/{a + 1}/{a + 1} {b + 1}/{b + 1}/{b + 1} {c + 1}/{c + 1}/{c + 1}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


def test_faces_that_refer_to_normals_a_file_lacks_load_with_a_note(tmp_path):
    """The SMPL template's habit: its faces name normals and it has none. trimesh reads it; the
    normals are recomputed anyway, so the references are ignored and a note says so."""
    mesh = ball()
    folder = scan_folder(tmp_path, "smpl.obj", smpl_style_obj(mesh, normals=False).encode())
    Image.new("RGB", (8, 8), (200, 150, 100)).save(folder / "albedo.png")
    assert len(trimesh.load(folder / "smpl.obj", force="mesh", process=False).faces) == len(mesh.faces)
    notes = check_mesh_file(folder / "smpl.obj")
    assert notes == [f"{len(mesh.faces)} faces refer to normals (first at line {2 * len(mesh.vertices) + 1}) but "
                     "the file has no vn record: the references are ignored, normals are computed from the geometry"]
    scan = load_scan_path(folder / "smpl.obj")
    assert len(scan.faces) == len(mesh.faces) and notes[0] in scan.notes


def test_a_normal_index_beyond_the_files_normals_is_still_refused(tmp_path):
    """Only a file with no normals at all is the exporter habit; one that has some and points past
    them is cut or broken."""
    text = smpl_style_obj(ball(), normals=True).replace("/1 ", "/99999 ", 1)
    folder = scan_folder(tmp_path, "bad.obj", text.encode())
    with pytest.raises(ScanError, match=r"line \d+: face refers to vn 99999, the file has 642"):
        check_mesh_file(folder / "bad.obj")
