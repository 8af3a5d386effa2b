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

from conftest import ASSETS as SHARED_ASSETS
from dataprep.mesh_files import check_mesh_file
from dataprep.scan import ScanError
from dataprep.scans import load_scan_path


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
