"""Albedo maps: linear decoding of sRGB textures, front/back colours, and texture orientation
checked against an independent lookup (trimesh UVs at the hit point + PIL) for OBJ, PLY and GLB."""
import shutil

import numpy as np
import trimesh
from PIL import Image

from dataprep.render.cameras import look_at, orbit_pose, perspective
from dataprep.render.observe import observe
from dataprep.inputs.scans import load_scan_path
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.inputs.prepare import prepare_scan


def srgb_decode(byte):
    """IEC 61966-2-1, written out here independently of dataprep.format.colour."""
    c = np.asarray(byte, np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _front_camera(scan, size=96, yaw=0.0, pitch=0.0):
    centre, radius = bounding_sphere(scan.vertices)
    distance = 1.1 * radius / np.sin(np.radians(15))
    pose = orbit_pose(yaw, pitch, distance, target=centre)
    return perspective(size, size, 30.0, pose)


def test_two_coloured_synthetic_person_front_red_back_blue(tmp_path):
    from dataprep.synth import procedural as synth

    obj = synth.write_synth_person(tmp_path / "person")
    scan = prepare_scan(obj.parent)
    camera = _front_camera(scan, size=128)
    maps = observe(build_scene(scan, camera), camera)
    # Pixels whose front and back hits are both on the torso, well inside it: the torso box spans
    # x in [-0.17, 0.17] and y in [0.85, 1.45] above the feet; the forearm crosses it at y ~ 1.10.
    # Back to the synthetic person's own coordinates (feet at y = 0) through the recorded transform.
    canonical = camera.unproject_depth(maps["depth_front"][..., 0])
    source = (np.linalg.inv(scan.transform) @ np.c_[canonical, np.ones(len(canonical))].T).T
    points = source[:, :3].reshape(128, 128, 3)
    torso = ((np.abs(points[..., 0]) < 0.08) & (points[..., 1] > 1.2) & (points[..., 1] < 1.4)
             & (maps["mask"][..., 0] > 0))
    assert torso.sum() > 20
    # The marker sits on the front torso at x in [0.09, 0.14]; |x| < 0.08 stays off it.
    np.testing.assert_allclose(maps["albedo_front"][torso], np.broadcast_to(srgb_decode(synth.FRONT_SRGB8), (torso.sum(), 3)), atol=1e-6)
    np.testing.assert_allclose(maps["albedo_back"][torso], np.broadcast_to(srgb_decode(synth.BACK_SRGB8), (torso.sum(), 3)), atol=1e-6)


def _independent_albedo(mesh: trimesh.Trimesh, image: Image.Image, points: np.ndarray) -> np.ndarray:
    """Albedo at surface points: nearest triangle, barycentric UV, nearest texel, sRGB decode."""
    _, _, triangle = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[triangle], points)
    uv = (mesh.visual.uv[mesh.faces[triangle]] * bary[..., None]).sum(axis=1)
    texels = np.asarray(image.convert("RGB"))
    h, w = texels.shape[:2]
    col = np.clip((uv[:, 0] % 1.0 * w).astype(int), 0, w - 1)
    row = np.clip(((1.0 - uv[:, 1] % 1.0) * h).astype(int), 0, h - 1)  # v = 0 is the bottom row
    return srgb_decode(texels[row, col])


def _check_orientation(scan, mesh, image, yaws=(0.0, 150.0)):
    for yaw in yaws:
        camera = _front_camera(scan, yaw=yaw, pitch=15.0)
        maps = observe(build_scene(scan, camera), camera)
        mask = maps["mask"].ravel() > 0
        points = camera.unproject_depth(maps["depth_front"][..., 0])[mask]
        got = maps["albedo_front"].reshape(-1, 3)[mask]
        expected = _independent_albedo(mesh, image, points)
        error = np.abs(got - expected).max(axis=1)
        # Bilinear (ours) vs nearest texel (lookup) differ only where the texture changes within a
        # texel; a flipped or mirrored texture would differ almost everywhere.
        flipped = mesh.copy()
        flipped.visual.uv = mesh.visual.uv * [1, -1] + [0, 1]
        wrong = np.abs(got - _independent_albedo(flipped, image, points)).max(axis=1)
        print(f"yaw {yaw}: mean error {error.mean():.4f} (v flipped: {wrong.mean():.4f}), "
              f"share > 0.05: {np.mean(error > 0.05):.3f} (v flipped: {np.mean(wrong > 0.05):.3f})")
        assert np.mean(error > 0.05) < 0.1 and error.mean() < 0.02
        assert np.mean(wrong > 0.05) > 3 * np.mean(error > 0.05)  # the check can tell a v-flip


def test_texture_orientation_obj_spot(assets):
    obj = assets / "scans" / "spot" / "spot_triangulated.obj"
    scan = load_scan_path(obj)
    mesh = trimesh.load(obj, process=False)
    _check_orientation(scan, mesh, Image.open(assets / "scans" / "spot" / "spot_texture.png"))


def test_texture_orientation_ply_with_sidecar_texture(assets, tmp_path):
    folder = tmp_path / "spot_ply"
    folder.mkdir()
    trimesh.load(assets / "scans" / "spot" / "spot_triangulated.obj", process=False).export(folder / "spot.ply")
    shutil.copy(assets / "scans" / "spot" / "spot_texture.png", folder / "albedo_map.png")
    (folder / "scan.toml").write_text('albedo = "albedo_map.png"\n')
    scan = load_scan_path(folder)
    mesh = trimesh.load(folder / "spot.ply", process=False)
    _check_orientation(scan, mesh, Image.open(folder / "albedo_map.png"))


def test_texture_orientation_glb_cesium_man(assets):
    glb = assets / "scans" / "CesiumMan" / "CesiumMan.glb"
    scan = load_scan_path(glb)
    mesh = trimesh.load(glb, process=False).to_geometry()  # node transforms applied
    image = mesh.visual.material.baseColorTexture
    _check_orientation(scan, mesh, image)


def test_ply_vertex_colours_decode_srgb_and_interpolate(tmp_path):
    # A quad of two triangles, sRGB colours per vertex, seen head-on: the centre pixel's albedo is
    # the barycentric mix of the decoded (linear) corner colours, not of the encoded bytes.
    vertices = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    colours = np.array([[255, 0, 0, 255], [255, 0, 0, 255], [0, 0, 255, 255], [0, 0, 255, 255]], np.uint8)
    path = tmp_path / "quad.ply"
    trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False).export(path)
    scan = load_scan_path(path)
    camera = perspective(33, 33, 40.0, look_at((0, 0, 4.0), (0, 0, 0)))
    maps = observe(build_scene(scan, camera), camera)
    # Pixel centre (16, 16) looks along the axis at (0, 0): halfway between the red and blue rows.
    np.testing.assert_allclose(maps["albedo_front"][16, 16], [0.5, 0.0, 0.5], atol=1e-5)
    # Top image row is +Y (blue) seen from +Z with y up: row 8 is nearer the blue edge.
    assert maps["albedo_front"][8, 16][2] > maps["albedo_front"][8, 16][0]
