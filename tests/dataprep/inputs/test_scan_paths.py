"""A scan reads only files inside its folder (issue 23, item 6; docs/scans.md, "Files a scan
reads"): what lies outside is neither the scan's own nor fingerprinted by the manifest, so naming
it is a ScanError that names the file, and a sidecar naming it fails the scan at discovery."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dataprep.inputs.budget import scan_estimate
from dataprep.inputs.inventory import scan_files
from dataprep.jobs.spec import JobSpec
from dataprep.inputs.scan import ScanError
from dataprep.inputs.scans import discover_scans, load_scan, load_scan_path

QUAD = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"


def png(path: Path, colour=(200, 100, 50)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((4, 4, 3), colour, np.uint8)).save(path)
    return path


def textured_obj(folder: Path, map_kd: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "person.mtl").write_text(f"newmtl skin\nmap_Kd {map_kd}\n")
    (folder / "person.obj").write_text("mtllib person.mtl\nusemtl skin\n" + QUAD)
    return folder / "person.obj"


def test_an_mtl_texture_out_of_the_folder_by_dotdot_is_refused_by_name(tmp_path):
    secret = png(tmp_path / "elsewhere" / "secret.png")
    obj = textured_obj(tmp_path / "scans" / "person", "../../elsewhere/secret.png")
    with pytest.raises(ScanError, match=r"secret\.png: texture named in person\.mtl lies outside the scan folder"):
        load_scan_path(obj.parent)
    # Not read by the estimate either (which would otherwise open its header).
    with pytest.raises(ScanError, match="secret.png"):
        scan_estimate(discover_scans(tmp_path / "scans")[0], JobSpec())
    assert secret not in scan_files(discover_scans(tmp_path / "scans")[0], tmp_path / "scans")


def test_an_absolute_map_kd_is_refused_by_name(tmp_path):
    secret = png(tmp_path / "elsewhere" / "abs.png")
    obj = textured_obj(tmp_path / "scans" / "person", str(secret))
    with pytest.raises(ScanError, match=r"abs\.png: texture named in person\.mtl lies outside"):
        load_scan_path(obj.parent)


def test_an_mtllib_out_of_the_folder_is_refused(tmp_path):
    (tmp_path / "shared.mtl").write_text("newmtl skin\nKd 1 0 0\n")
    folder = tmp_path / "scans" / "person"
    folder.mkdir(parents=True)
    (folder / "person.obj").write_text("mtllib ../../shared.mtl\n" + QUAD)
    with pytest.raises(ScanError, match=r"shared\.mtl: material library named in person\.obj lies outside"):
        load_scan_path(folder)


def test_a_gltf_external_buffer_out_of_the_folder_is_refused(tmp_path):
    blob = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)
    (tmp_path / "x.bin").write_bytes(blob)
    folder = tmp_path / "scans" / "thing"
    folder.mkdir(parents=True)
    document = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
                "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
                "buffers": [{"byteLength": len(blob), "uri": "../../x.bin"}],
                "bufferViews": [{"buffer": 0, "byteLength": len(blob)}],
                "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}]}
    (folder / "thing.gltf").write_text(json.dumps(document))
    with pytest.raises(ScanError, match=r"x\.bin: buffer named in thing\.gltf lies outside the scan folder"):
        load_scan_path(folder)


def test_a_sidecar_mesh_given_as_an_absolute_path_fails_at_discovery(tmp_path):
    outside = textured_obj(tmp_path / "elsewhere", "tex.png")
    png(outside.parent / "tex.png")
    folder = tmp_path / "scans" / "person"
    folder.mkdir(parents=True)
    (folder / "scan.toml").write_text(f'mesh = "{outside}"\n')
    source, = discover_scans(tmp_path / "scans")
    assert source.problem is not None and source.mesh is None          # nothing to render, from the start
    assert source.problem.path == folder / "scan.toml"
    assert str(outside) in source.problem.reason and "outside the scan folder" in source.problem.reason
    with pytest.raises(ScanError, match="scan.toml: key 'mesh'"):
        load_scan(source)


def test_a_sidecar_albedo_out_of_the_folder_by_dotdot_fails_at_discovery(tmp_path):
    png(tmp_path / "scans" / "shared_albedo.png")
    obj = textured_obj(tmp_path / "scans" / "person", "tex.png")
    png(obj.parent / "tex.png")
    (obj.parent / "scan.toml").write_text('albedo = "../shared_albedo.png"\n')
    source, = discover_scans(tmp_path / "scans")
    assert source.problem is not None
    assert "key 'albedo'" in source.problem.reason and "shared_albedo.png" in source.problem.reason


def test_a_texture_in_a_subfolder_still_loads(tmp_path):
    obj = textured_obj(tmp_path / "scans" / "person", "tex/skin.png")
    png(obj.parent / "tex" / "skin.png", (10, 20, 30))
    (obj.parent / "scan.toml").write_text('albedo = "tex/skin.png"\n')
    source, = discover_scans(tmp_path / "scans")
    assert source.problem is None
    scan = load_scan(source)
    assert scan.texture_source == obj.parent / "tex" / "skin.png"
    assert obj.parent / "tex" / "skin.png" in scan_files(source, tmp_path / "scans")
    # A '..' that stays inside the folder is inside.
    (obj.parent / "person.mtl").write_text("newmtl skin\nmap_Kd tex/../tex/skin.png\n")
    (obj.parent / "scan.toml").unlink()
    assert load_scan_path(obj.parent).texture.shape == (4, 4, 3)


def test_a_mesh_loose_in_the_root_reads_only_files_beside_it_named_after_it(tmp_path):
    root = tmp_path / "scans"
    textured_obj(root, "tex/person_albedo.png")
    png(root / "tex" / "person_albedo.png")
    source, = discover_scans(root)
    assert source.texture_prefix == "person"
    with pytest.raises(ScanError, match=r"person_albedo\.png: texture named in person\.mtl is not beside person\.obj"):
        load_scan(source)
    # Beside it and named after it: read, and fingerprinted.
    (root / "person.mtl").write_text("newmtl skin\nmap_Kd person_albedo.png\n")
    png(root / "person_albedo.png")
    assert load_scan(source).texture_source == root / "person_albedo.png"
    assert root / "person_albedo.png" in scan_files(source, root)
