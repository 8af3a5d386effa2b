"""The refusals a user meets in the first hour on their own scans say what was found and what to do
(issue 26, item 2): each message is checked by its text, on the layouts real collections have."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import trimesh
from PIL import Image

from dataprep.inputs.hdri import load_environment
from dataprep.inputs.inventory import hdri_inventory, scan_inventory
from dataprep.inputs.scan import ScanError
from dataprep.inputs.prepare import prepare_scan
from dataprep.inputs.scans import discover_scans, load_scan, load_scan_path
from dataprep.synth.procedural import write_synth_hdri


def textured_obj(folder: Path, name: str, height: float = 1.7) -> Path:
    """A box `height` tall with UVs and no material: its albedo must come from a loose image."""
    folder.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box((0.4, height, 0.3))
    lines = [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in box.vertices]
    lines += [f"vt {u:.3f} {v:.3f}" for u, v in (box.vertices[:, :2] / max(height, 1e-9) + 0.5).clip(0, 1)]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in box.faces]
    path = folder / name
    path.write_text("\n".join(lines) + "\n")
    return path


def image(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (8, 8), (180, 140, 120)).save(path)
    return path


def refusal(call, *args) -> str:
    with pytest.raises(ScanError) as error:
        call(*args)
    return str(error.value)


def test_a_missing_scan_root_is_said_not_to_exist(tmp_path):
    assert refusal(discover_scans, tmp_path / "nowhere") == f"{tmp_path / 'nowhere'}: folder of scans does not exist"


def test_a_mesh_file_given_as_the_scan_root_points_at_its_folders_parent_and_at_view(tmp_path):
    mesh = textured_obj(tmp_path / "scans" / "ann", "ann.obj")
    assert refusal(discover_scans, mesh) == (
        f"{mesh}: is a mesh file, not a folder of scans: --scans takes the folder that holds the scans "
        f"(here {tmp_path / 'scans'}); one scan renders with dataprep view --scan {mesh}")


def test_a_file_given_as_a_folder_of_hdris_names_its_folder(tmp_path):
    sky = write_synth_hdri(tmp_path / "hdri" / "museum.exr")
    assert refusal(hdri_inventory, sky) == (
        f"{sky}: is a file, not a folder of HDRIs: --hdri takes a folder (this file is in {tmp_path / 'hdri'})")
    assert refusal(hdri_inventory, tmp_path / "none") == f"{tmp_path / 'none'}: folder of HDRIs does not exist"


def test_a_folder_given_as_one_hdri_lists_the_maps_it_holds(tmp_path):
    write_synth_hdri(tmp_path / "hdri" / "museum.exr")
    assert refusal(load_environment, tmp_path / "hdri") == (
        f"{tmp_path / 'hdri'}: is a folder, not an HDRI file: name one .exr or .hdr file (it holds museum.exr)")


def test_one_scans_folder_given_as_the_scan_root_is_recognised_by_its_texture_folder(tmp_path):
    """RenderPeople's layout: rp_x_100k.obj beside tex/rp_x_dif_2k.jpg. Given as --scans, the mesh is
    a loose scan whose texture misses its prefix, and tex/ is not a scan: both say so."""
    folder = tmp_path / "rp_x"
    mesh = textured_obj(folder, "rp_x_100k.obj")
    image(folder / "tex" / "rp_x_dif_2k.jpg")
    sources, skipped = scan_inventory(folder)
    assert [s.mesh for s in sources] == [mesh]
    assert [(s.path, s.reason) for s in skipped] == [("tex", (
        f"a texture folder beside a mesh: {folder} looks like one scan's folder, not a folder of scans; "
        f"give its parent (--scans {tmp_path}) or render it alone with dataprep view --scan {folder}"))]
    assert refusal(load_scan, sources[0]) == (
        f"{mesh}: no albedo: neither UVs with a texture nor vertex colours, and no loose texture: the images in "
        f"{folder} (tex/rp_x_dif_2k.jpg) miss the naming rule (a loose texture's name contains one of albedo, "
        f"diffuse, basecolor, base_color, _dif, _texture and starts with 'rp_x_100k'); rename the albedo image "
        f"to match it, or name it with albedo = \"...\" in scan.toml")


def test_a_texture_that_misses_the_naming_rule_is_named_with_the_rule(tmp_path):
    """The SMPL template's folder: smpl_uv.obj beside texture.png."""
    mesh = textured_obj(tmp_path / "smpl", "smpl_uv.obj")
    image(tmp_path / "smpl" / "texture.png")
    assert refusal(load_scan_path, tmp_path / "smpl") == (
        f"{mesh}: no albedo: neither UVs with a texture nor vertex colours, and no loose texture: the images in "
        f"{tmp_path / 'smpl'} (texture.png) miss the naming rule (a loose texture's name contains one of albedo, "
        f"diffuse, basecolor, base_color, _dif, _texture); rename the albedo image to match it, or name it with "
        f"albedo = \"...\" in scan.toml")
    bare = textured_obj(tmp_path / "bare", "bare.obj")
    assert refusal(load_scan_path, bare).endswith(
        f"no albedo: neither UVs with a texture nor vertex colours, and no image in {tmp_path / 'bare'} "
        f"or its tex/, textures/ subfolder")


def test_a_folder_of_symlinked_scan_folders_says_links_are_not_followed(tmp_path):
    real = tmp_path / "elsewhere" / "ann"
    textured_obj(real, "ann.obj")
    (tmp_path / "scans" / "batch").mkdir(parents=True)
    os.symlink(real, tmp_path / "scans" / "batch" / "ann")
    _, skipped = scan_inventory(tmp_path / "scans")
    assert [(s.path, s.reason) for s in skipped] == [("batch", (
        "holds only symlinked folders (ann), which are not followed: link or copy the scan folder itself "
        "into the scan root"))]


def test_an_absurd_scale_names_both_sidecar_keys_that_fix_it(tmp_path):
    mesh = textured_obj(tmp_path / "tiny", "body.obj", height=0.001)
    image(tmp_path / "tiny" / "albedo.png")
    message = refusal(prepare_scan, tmp_path / "tiny")
    assert message.startswith(f"{mesh}: absurd scale: height along the up axis is 0.001 file units")
    assert message.endswith("set unit (m, cm, mm, in) or height_m (the scan's real height, for heads and busts) "
                            "in scan.toml")


def obj_with_mtl(folder: Path, map_kd: str, usemtl: bool = True) -> Path:
    mesh = textured_obj(folder, "body.obj")
    lines = mesh.read_text().splitlines()
    head = ["mtllib body.mtl"] + (["usemtl skin"] if usemtl else [])
    mesh.write_text("\n".join(head + lines) + "\n")
    (folder / "body.mtl").write_text(f"newmtl skin\nKd 1 1 1\nmap_Kd {map_kd}\n")
    return mesh


@pytest.mark.parametrize("map_kd", ["-s 1 1 1 Textures\\Body_Albedo.PNG", '"Textures/Body_Albedo.PNG"'])
def test_a_texture_named_with_windows_separators_options_and_other_letter_case_loads_with_a_note(tmp_path, map_kd):
    """Exporters on Windows write backslashes, options before the file and the case the artist
    typed; on Linux the file is textures/body_albedo.png. It is found, and the note says how."""
    mesh = obj_with_mtl(tmp_path / "scan", map_kd)
    image(tmp_path / "scan" / "textures" / "body_albedo.png")
    scan = load_scan_path(mesh)
    assert scan.texture_source == tmp_path / "scan" / "textures" / "body_albedo.png"
    written = map_kd.split()[-1]                    # as the MTL writes it
    assert f"texture {written} named in body.mtl found as textures/body_albedo.png (letter case differs)" in scan.notes


def test_an_obj_without_usemtl_takes_its_only_material_texture(tmp_path):
    mesh = obj_with_mtl(tmp_path / "scan", "albedo.png", usemtl=False)
    image(tmp_path / "scan" / "albedo.png")
    scan = load_scan_path(mesh)
    assert scan.texture_source == tmp_path / "scan" / "albedo.png" and scan.uv is not None
