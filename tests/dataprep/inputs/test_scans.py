"""Loading scans: every format against hand-made files, the real assets, and bad input."""
import base64
import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from dataprep.inputs.scan import ScanError
from dataprep.inputs.scans import discover_scans, load_scan, load_scan_path, source_for_path

ASSETS = Path(__file__).resolve().parents[4] / "shared" / "assets"


def srgb(c8):
    """The IEC 61966-2-1 decoding, written out here as the oracle."""
    c = np.asarray(c8, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


TOP, BOTTOM = (200, 100, 50), (10, 20, 30)


def two_row_png(path, size=(4, 2)):
    """Top row TOP, bottom row BOTTOM."""
    pixels = np.zeros((size[1], size[0], 3), dtype=np.uint8)
    pixels[: size[1] // 2], pixels[size[1] // 2:] = TOP, BOTTOM
    Image.fromarray(pixels).save(path, format="PNG")


QUAD = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
f 1/1 2/2 3/3
f 1/1 3/3 4/4
"""


def write_obj_scan(folder, mtl=True, texture="albedo.png"):
    folder.mkdir(parents=True, exist_ok=True)
    if mtl:
        (folder / "quad.mtl").write_text(f"newmtl skin\nKd 0.8 0.8 0.8\nmap_Kd {texture}\n")
        (folder / "quad.obj").write_text("mtllib quad.mtl\nusemtl skin\n" + QUAD)
    else:
        (folder / "quad.obj").write_text(QUAD)
    return folder / "quad.obj"


def test_obj_mtl_png(tmp_path):
    write_obj_scan(tmp_path / "person")
    two_row_png(tmp_path / "person" / "albedo.png")
    scan = load_scan_path(tmp_path / "person")
    assert scan.scan_id == "person" and len(scan.faces) == 2
    assert scan.texture.dtype == np.float32 and scan.texture.shape == (2, 4, 3)
    np.testing.assert_allclose(scan.texture[0, 0], srgb(TOP), atol=1e-6)      # top row first
    np.testing.assert_allclose(scan.texture[1, 3], srgb(BOTTOM), atol=1e-6)
    # For this quad vt = (x, y): v = 0 stays at the bottom (no flip on the OBJ path).
    np.testing.assert_allclose(scan.uv, scan.vertices[:, :2])
    assert scan.texture_source == tmp_path / "person" / "albedo.png"


def test_obj_loose_renderpeople_texture(tmp_path):
    folder = tmp_path / "rp_test_001_OBJ"
    write_obj_scan(folder, mtl=False)
    (folder / "tex").mkdir()
    Image.new("RGB", (8, 8), (180, 120, 90)).save(folder / "tex" / "rp_test_001_dif_2k.jpg", quality=100)
    Image.new("RGB", (8, 8), (128, 128, 255)).save(folder / "tex" / "rp_test_001_norm_2k.jpg")
    scan = load_scan_path(folder)
    assert scan.texture_source.name == "rp_test_001_dif_2k.jpg"
    # JPEG may move a flat colour by a step or two: bracket it with the formula.
    for channel, value in enumerate((180, 120, 90)):
        assert srgb(value - 2) <= scan.texture[4, 4, channel] <= srgb(value + 2)


def test_two_loose_textures_are_ambiguous(tmp_path):
    folder = tmp_path / "scan"
    write_obj_scan(folder, mtl=False)
    two_row_png(folder / "body_albedo.png")
    two_row_png(folder / "body_diffuse.png")
    with pytest.raises(ScanError, match="body_albedo.png.*body_diffuse.png"):
        load_scan_path(folder)
    (folder / "scan.toml").write_text('albedo = "body_diffuse.png"\n')
    assert load_scan_path(folder).texture_source.name == "body_diffuse.png"


def test_ply_vertex_colours(tmp_path):
    path = tmp_path / "colours.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
                    "property uchar alpha\nelement face 1\nproperty list uchar int vertex_indices\n"
                    "end_header\n0 0 0 255 0 10 128\n1 0 0 0 128 0 255\n0 1 0 30 60 90 255\n3 0 1 2\n")
    scan = load_scan_path(path)
    assert scan.texture is None and scan.vertex_colors.shape == (3, 3)
    assert scan.vertex_colors.dtype == np.float32
    expected = {(0, 0, 0): (255, 0, 10), (1, 0, 0): (0, 128, 0), (0, 1, 0): (30, 60, 90)}
    for vertex, colour in zip(scan.vertices, scan.vertex_colors):
        np.testing.assert_allclose(colour, srgb(expected[tuple(vertex)]), atol=1e-6)


def test_glb_node_transform_and_base_colour_factor(tmp_path):
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    image = Image.new("RGB", (4, 4), TOP)
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=image,
                                                   baseColorFactor=[0.5, 1.0, 0.25, 1.0])
    uv = np.full((len(box.vertices), 2), 0.5)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    # Node transform: a quarter turn about X (y -> z) then a shift by (10, 0, 0).
    transform = np.array([[1, 0, 0, 10], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=float)
    scene = trimesh.Scene()
    scene.add_geometry(box, transform=transform)
    (tmp_path / "box.glb").write_bytes(scene.export(file_type="glb"))
    scan = load_scan_path(tmp_path / "box.glb")
    # Extents (1, 2, 3) become (1, 3, 2) about the centre (10, 0, 0).
    np.testing.assert_allclose(scan.vertices.min(axis=0), [9.5, -1.5, -1.0], atol=1e-6)
    np.testing.assert_allclose(scan.vertices.max(axis=0), [10.5, 1.5, 1.0], atol=1e-6)
    # baseColorFactor is linear, stored by trimesh as 8 bits: allow that quantisation.
    np.testing.assert_allclose(scan.texture[0, 0], srgb(TOP) * [0.5, 1.0, 0.25], rtol=5e-3)


def _data_uri(kind, payload):
    return f"data:{kind};base64," + base64.b64encode(payload).decode()


def test_gltf_written_by_hand_uv_convention(tmp_path):
    """A glTF whose texcoord (0, 0) is the image's top-left texel (glTF convention) must come
    out as uv (0, 1) here, sampling the top row; the node matrix is applied."""
    png = io.BytesIO()
    two_row_png(png, size=(2, 2))
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    texcoords = np.array([[0, 0], [1, 0], [0, 1]], dtype=np.float32)
    indices = np.array([0, 1, 2, 0], dtype=np.uint16)       # padded to 4-byte alignment
    data = positions.tobytes() + texcoords.tobytes() + indices.tobytes()
    gltf = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        # column-major: uniform scale 2, then translation (0, 5, 0)
        "nodes": [{"mesh": 0, "matrix": [2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 2, 0, 0, 5, 0, 1]}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1},
                                    "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0},
                                                "baseColorFactor": [0.6, 1.0, 0.2, 1.0]}}],
        "textures": [{"source": 0}],
        "images": [{"uri": _data_uri("image/png", png.getvalue())}],
        "buffers": [{"byteLength": len(data), "uri": _data_uri("application/octet-stream", data)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                        {"buffer": 0, "byteOffset": 36, "byteLength": 24},
                        {"buffer": 0, "byteOffset": 60, "byteLength": 6}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
             "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"},
            {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"}],
    }
    (tmp_path / "tri.gltf").write_text(json.dumps(gltf))
    scan = load_scan_path(tmp_path / "tri.gltf")
    expected = {(0, 5, 0): (0, 1), (2, 5, 0): (1, 1), (0, 7, 0): (0, 0)}
    assert len(scan.vertices) == 3
    for vertex, uv in zip(scan.vertices, scan.uv):
        np.testing.assert_allclose(uv, expected[tuple(np.round(vertex).astype(int))], atol=1e-7)
    np.testing.assert_allclose(scan.texture[0, 0], srgb(TOP) * [0.6, 1.0, 0.2], rtol=5e-3)
    np.testing.assert_allclose(scan.texture[1, 0], srgb(BOTTOM) * [0.6, 1.0, 0.2], rtol=5e-3)


@pytest.mark.skipif(not ASSETS.is_dir(), reason="shared assets absent")
def test_real_spot_obj():
    folder = ASSETS / "scans" / "spot"
    scan = load_scan_path(folder)
    obj = (folder / "spot_triangulated.obj").read_text().splitlines()
    assert len(scan.faces) == sum(line.startswith("f ") for line in obj)
    assert scan.uv.shape == (len(scan.vertices), 2) and scan.texture.shape == (1024, 1024, 3)
    pixels = np.asarray(Image.open(folder / "spot_texture.png").convert("RGB"))
    np.testing.assert_allclose(scan.texture[100, 700], srgb(pixels[100, 700]), atol=1e-6)


@pytest.mark.skipif(not ASSETS.is_dir(), reason="shared assets absent")
def test_real_cesium_man_glb_is_y_up_after_node_transform():
    scan = load_scan_path(ASSETS / "scans" / "CesiumMan" / "CesiumMan.glb")
    extent = scan.vertices.max(axis=0) - scan.vertices.min(axis=0)
    assert extent[1] == pytest.approx(1.5, rel=0.03)
    assert extent[1] > 2 * extent[2]                 # tall along Y, thin along Z
    assert scan.texture.shape == (1024, 1024, 3) and scan.uv.shape == (len(scan.vertices), 2)


def test_discovery_names_sorting_and_problems(tmp_path):
    write_obj_scan(tmp_path / "b.scan")                              # dot -> underscore
    write_obj_scan(tmp_path / "a")
    (tmp_path / "a" / "extra.ply").write_text("ply\n")                # two meshes: ambiguous
    (tmp_path / "c.v2.obj").write_text(QUAD)                          # loose mesh in the root
    (tmp_path / "notes").mkdir()                                      # no mesh: not a scan
    (tmp_path / ".hidden").mkdir()
    write_obj_scan(tmp_path / ".hidden")
    write_obj_scan(tmp_path / "two")
    (tmp_path / "two" / "other.obj").write_text(QUAD)
    (tmp_path / "two" / "scan.toml").write_text('mesh = "other.obj"\nup = "+z"\nfacing = "-y"\nunit = "cm"\n')
    sources = discover_scans(tmp_path)
    assert [s.scan_id for s in sources] == ["a", "b_scan", "c_v2", "two"]
    assert sources[0].problem is not None
    with pytest.raises(ScanError, match=r"extra\.ply.*quad\.obj"):
        load_scan(sources[0])
    assert sources[2].mesh == tmp_path / "c.v2.obj" and sources[2].problem is None
    assert sources[3].mesh.name == "other.obj"
    assert sources[3].frame == {"up": "+z", "facing": "-y", "unit": "cm", "height_m": None}


def test_shared_scan_id_fails_both(tmp_path):
    write_obj_scan(tmp_path / "x.y")
    write_obj_scan(tmp_path / "x_y")
    sources = discover_scans(tmp_path)
    assert [s.scan_id for s in sources] == ["x_y", "x_y"]
    assert all(s.problem is not None for s in sources)


@pytest.mark.parametrize("text, key", [
    ('colour = "red"\n', "colour"),
    ('up = "up"\n', "up"),
    ('unit = "feet"\n', "unit"),
    ('facing = 3\n', "facing"),
    ('up = "+y"\nfacing = "-y"\n', "facing"),
])
def test_bad_sidecar_names_file_and_key(tmp_path, text, key):
    write_obj_scan(tmp_path / "s")
    two_row_png(tmp_path / "s" / "albedo.png")
    (tmp_path / "s" / "scan.toml").write_text(text)
    with pytest.raises(ScanError) as err:
        load_scan_path(tmp_path / "s")
    assert "scan.toml" in str(err.value) and key in str(err.value)


def test_sidecar_that_is_not_toml(tmp_path):
    write_obj_scan(tmp_path / "s")
    (tmp_path / "s" / "scan.toml").write_text("up = [unclosed\n")
    with pytest.raises(ScanError, match="scan.toml.*TOML"):
        load_scan(discover_scans(tmp_path)[0])


def _bad_texture(folder):
    write_obj_scan(folder, texture="broken.png")
    (folder / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    return "broken.png"


def _missing_texture(folder):
    write_obj_scan(folder, texture="gone.png")
    return "gone.png"


def _empty_mesh(folder):
    folder.mkdir()
    (folder / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    return "points.obj"


def _nan_vertex(folder):
    path = write_obj_scan(folder)
    two_row_png(folder / "albedo.png")
    path.write_text(path.read_text().replace("v 1 1 0", "v nan 1 0"))
    return "quad.obj"


def _no_albedo(folder):
    folder.mkdir()
    (folder / "bare.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return "bare.obj"


def _corrupt_glb(folder):
    folder.mkdir()
    (folder / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    return "broken.glb"


def _missing_sidecar_mesh(folder):
    write_obj_scan(folder)
    (folder / "scan.toml").write_text('mesh = "elsewhere.obj"\n')
    return "elsewhere.obj"


@pytest.mark.parametrize("make", [_bad_texture, _missing_texture, _empty_mesh, _nan_vertex,
                                  _no_albedo, _corrupt_glb, _missing_sidecar_mesh])
def test_bad_input_is_one_scan_error_naming_the_file(tmp_path, make):
    name = make(tmp_path / "scan")
    with pytest.raises(ScanError) as err:
        load_scan_path(tmp_path / "scan")
    assert name in str(err.value)


def test_missing_path(tmp_path):
    with pytest.raises(ScanError, match="nowhere.obj"):
        load_scan_path(tmp_path / "nowhere.obj")


def _box_glb(path, parts):
    """A GLB of unit boxes, one per (material, x offset), every UV at the middle (0.5, 0.5)."""
    scene = trimesh.Scene()
    for material, x in parts:
        box = trimesh.creation.box()
        box.visual = trimesh.visual.TextureVisuals(uv=np.full((8, 2), 0.5), material=material)
        scene.add_geometry(box, transform=trimesh.transformations.translation_matrix((x, 0, 0)))
    path.write_bytes(scene.export(file_type="glb"))


def test_glb_two_materials_are_packed_into_one_atlas(tmp_path):
    PBR = trimesh.visual.material.PBRMaterial
    textured = PBR(baseColorTexture=Image.new("RGB", (8, 8), TOP), baseColorFactor=[0.5, 0.5, 0.5, 1.0])
    flat = PBR(baseColorFactor=[0.2, 0.4, 0.6, 1.0])
    _box_glb(tmp_path / "two.glb", [(textured, 0.0), (flat, 10.0)])
    scan = load_scan_path(tmp_path / "two.glb")
    height, width = scan.texture.shape[:2]
    for x, expected in ((0.0, srgb(TOP) * 0.5), (10.0, [0.2, 0.4, 0.6])):
        u, v = scan.uv[np.isclose(scan.vertices[:, 0], x + 0.5)][0]
        texel = scan.texture[int((1 - v) * height), int(u * width)]       # v = 0 is the bottom row
        np.testing.assert_allclose(texel, expected, rtol=0.03, atol=2e-3)  # 8-bit atlas in between
    assert any("atlas" in note for note in scan.notes)


def test_glb_vertex_colours_are_linear(tmp_path):
    box = trimesh.creation.box()
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.tile([128, 64, 255, 255], (8, 1)))
    (tmp_path / "coloured.glb").write_bytes(trimesh.Scene(box).export(file_type="glb"))
    scan = load_scan_path(tmp_path / "coloured.glb")
    # glTF COLOR_0 is linear by the specification: no sRGB decoding.
    np.testing.assert_allclose(scan.vertex_colors, np.tile([128 / 255, 64 / 255, 1.0], (8, 1)), atol=1e-6)


def test_glb_with_undecodable_embedded_texture(tmp_path):
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.new("RGB", (8, 8), TOP),
                                                   baseColorFactor=[1.0, 1.0, 1.0, 1.0])
    _box_glb(tmp_path / "box.glb", [(material, 0.0)])
    data = (tmp_path / "box.glb").read_bytes()
    assert data.count(b"IHDR") == 1
    (tmp_path / "box.glb").write_bytes(data.replace(b"IHDR", b"XXXX"))       # PNG no longer opens
    with pytest.raises(ScanError, match=r"box\.glb.*cannot decode"):
        load_scan_path(tmp_path / "box.glb")


def test_mesh_file_in_its_own_folder_is_that_folders_scan(tmp_path):
    write_obj_scan(tmp_path / "p.1")
    two_row_png(tmp_path / "p.1" / "albedo.png")
    (tmp_path / "p.1" / "scan.toml").write_text('up = "+z"\nfacing = "-y"\n')
    scan = load_scan_path(tmp_path / "p.1" / "quad.obj")
    assert scan.scan_id == "p_1"
    assert source_for_path(tmp_path / "p.1" / "quad.obj").frame == {"up": "+z", "facing": "-y", "unit": "auto", "height_m": None}


def test_obj_vertex_colours_with_uvs_but_no_texture(tmp_path):
    # `v x y z r g b` (float sRGB colours) with `vt` lines and no material: the colours are the albedo.
    folder = tmp_path / "coloured"
    folder.mkdir()
    (folder / "c.obj").write_text("v 0 0 0 1 0 0\nv 1 0 0 1 0 0\nv 0 1 0 0.5 0.5 0.5\n"
                                  "vt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    scan = load_scan_path(folder)
    assert scan.texture is None and scan.vertex_colors is not None
    by_position = {tuple(v): c for v, c in zip(scan.vertices.tolist(), scan.vertex_colors.tolist())}
    np.testing.assert_allclose(by_position[(0.0, 0.0, 0.0)], [1, 0, 0], atol=1e-6)
    grey = ((0.5 + 0.055) / 1.055) ** 2.4  # sRGB decoding written out
    np.testing.assert_allclose(by_position[(0.0, 1.0, 0.0)], [grey] * 3, atol=1e-6)


def test_loose_texture_of_a_root_mesh_must_match_its_whole_stem(tmp_path):
    # Two meshes loose in one folder: each is its own scan and takes only textures named after it.
    (tmp_path / "other.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "body.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    two_row_png(tmp_path / "body2_albedo.png")
    with pytest.raises(ScanError, match="no albedo"):
        load_scan_path(tmp_path / "body.obj")
    two_row_png(tmp_path / "body_albedo.png")
    assert load_scan_path(tmp_path / "body.obj").texture_source.name == "body_albedo.png"
