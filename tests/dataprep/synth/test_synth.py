"""The synthetic person and HDRI, checked with oracles of their own: a plain OBJ parser,
a numpy ray-triangle intersector and PIL texel lookups, not values copied from synth.py."""
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import trimesh
from PIL import Image

from dataprep.synth import procedural as synth
from dataprep.format.colour import srgb_to_linear


@pytest.fixture(scope="module")
def person(tmp_path_factory) -> Path:
    return synth.write_synth_person(tmp_path_factory.mktemp("person"))


@pytest.fixture(scope="module")
def mesh(person) -> trimesh.Trimesh:
    return trimesh.load(person, force="mesh")


@pytest.fixture(scope="module")
def texture(person) -> np.ndarray:
    return np.asarray(Image.open(person.parent / "albedo.png").convert("RGB"))


def parse_obj(path: Path):
    """{group: (vertices, faces, uv, face_uv)} with each group's indices made local."""
    v, vt, groups, name = [], [], {}, None
    for line in path.read_text().splitlines():
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "v":
            v.append([float(x) for x in tok[1:4]])
        elif tok[0] == "vt":
            vt.append([float(x) for x in tok[1:3]])
        elif tok[0] == "g":
            name = tok[1]
            groups[name] = ([], [])
        elif tok[0] == "f":
            corners = [c.split("/") for c in tok[1:]]
            groups[name][0].append([int(c[0]) - 1 for c in corners])
            groups[name][1].append([int(c[1]) - 1 for c in corners])
    v, vt, out = np.array(v), np.array(vt), {}
    for name, (f, ft) in groups.items():
        f, ft = np.array(f), np.array(ft)
        used, local = np.unique(f, return_inverse=True)
        out[name] = (v[used], local.reshape(f.shape), vt, ft)
    return out


def texel(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel, OBJ convention: v = 0 is the bottom row."""
    h, w = img.shape[:2]
    col = np.clip((uv[..., 0] * w).astype(int), 0, w - 1)
    row = np.clip(((1.0 - uv[..., 1]) * h).astype(int), 0, h - 1)
    return img[row, col]


def bilinear_footprint(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(..., 4, 3): the four texels a bilinear filter (texel centres at +0.5) would blend."""
    h, w = img.shape[:2]
    x, y = uv[..., 0] * w - 0.5, (1.0 - uv[..., 1]) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    taps = [(y0 + dy, x0 + dx) for dy in (0, 1) for dx in (0, 1)]
    return np.stack([img[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)] for r, c in taps], -2)


def ray_hits(mesh: trimesh.Trimesh, origin, direction):
    """All hits of one ray (Moller-Trumbore over every triangle): (t, face, barycentric), by t."""
    tri = mesh.triangles
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - tri[:, 0]
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    faces = np.flatnonzero(hit)[np.argsort(t[hit])]
    # A ray through an edge shared by two triangles crosses the surface once, not twice.
    faces = faces[np.concatenate([[True], np.diff(t[faces]) > 1e-9])]
    bary = np.stack([1 - u - v, u, v], 1)[faces]
    return t[faces], faces, bary


def hit_colours(mesh, img, origin, direction):
    """Texel colour at every hit, from the interpolated UV; plus the hit points."""
    t, faces, bary = ray_hits(mesh, origin, direction)
    uv = np.einsum("ij,ijk->ik", bary, mesh.visual.uv[mesh.faces[faces]])
    points = np.asarray(origin) + t[:, None] * np.asarray(direction)
    return texel(img, uv), points


def test_files_are_deterministic(tmp_path):
    for sub in ("a", "b"):
        synth.write_synth_person(tmp_path / sub, seed=3)
        synth.write_synth_hdri(tmp_path / sub / "sky.exr", seed=3)
    for name in ("synth_person.obj", "synth_person.mtl", "albedo.png", "sky.exr"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    # Another seed changes the texture (skin tone, trouser noise), never the geometry.
    synth.write_synth_person(tmp_path / "c", seed=4)
    assert (tmp_path / "c" / "synth_person.obj").read_bytes() == (tmp_path / "a" / "synth_person.obj").read_bytes()
    assert (tmp_path / "c" / "albedo.png").read_bytes() != (tmp_path / "a" / "albedo.png").read_bytes()


def test_obj_loads_with_uvs_and_texture(person, mesh):
    assert "map_Kd albedo.png" in (person.parent / "synth_person.mtl").read_text()
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
    assert mesh.visual.uv.shape == (len(mesh.vertices), 2)
    assert mesh.visual.material.image.size == (synth.TEXTURE_SIZE, synth.TEXTURE_SIZE)
    assert len(mesh.faces) > 10_000


def test_human_sized_and_upright(mesh):
    lo, hi = mesh.bounds
    assert lo[1] == pytest.approx(0.0, abs=1e-6)
    assert hi[1] - lo[1] == pytest.approx(synth.HEIGHT_M, abs=1e-5)
    assert np.argmax(hi - lo) == 1
    assert 1.7 <= synth.HEIGHT_M <= 1.8


def test_every_part_is_closed_and_outward(person):
    parts = parse_obj(person)
    assert {"torso", "head", "forearm_r", "upper_arm_r", "arm_l", "leg_r", "leg_l"} <= set(parts)
    for name, (v, f, _, _) in parts.items():
        m = trimesh.Trimesh(v, f, process=False)
        assert m.is_watertight and m.is_winding_consistent, name
        assert m.volume > 0, name   # positive signed volume: faces are counter-clockwise outside


def test_torso_halves_are_flat_colours_up_to_the_seam(person, texture):
    v, f, vt, ft = parse_obj(person)["torso"]
    normals = trimesh.Trimesh(v, f, process=False).face_normals
    centroid = v[f].mean(1)
    front, back = normals[:, 2] > 1e-6, normals[:, 2] < -1e-6
    assert front.sum() > 1000 and back.sum() > 1000
    # Every corner and centroid of a back face filters (bilinear) to exactly the back colour.
    uv_back = np.concatenate([vt[ft[back]], vt[ft[back]].mean(1, keepdims=True)], 1)
    assert (bilinear_footprint(texture, uv_back) == synth.BACK_SRGB8).all()
    # Front faces: front colour, except the marker, which lies on the person's left (+X).
    uv_front = np.concatenate([vt[ft[front]], vt[ft[front]].mean(1, keepdims=True)], 1)
    taps = bilinear_footprint(texture, uv_front).reshape(front.sum(), -1, 3)
    is_front = (taps == synth.FRONT_SRGB8).all(-1)
    is_marker = (taps == synth.MARKER_SRGB8).all(-1)
    assert (is_front | is_marker).all(1).sum() > 0.9 * front.sum()
    has_marker = is_marker.any(1)
    assert has_marker.sum() > 10 and (centroid[front][has_marker, 0] > 0.05).all()
    assert ((is_front | is_marker).all(1) | has_marker).all()   # blends only near the marker


def test_albedo_constants_decode_the_texture():
    assert synth.FRONT_ALBEDO == pytest.approx(srgb_to_linear(np.array(synth.FRONT_SRGB8) / 255.0))
    assert synth.BACK_ALBEDO == pytest.approx(srgb_to_linear(np.array(synth.BACK_SRGB8) / 255.0))
    assert synth.FRONT_ALBEDO[0] > 0.5 > synth.FRONT_ALBEDO[2]   # red front, blue back
    assert synth.BACK_ALBEDO[2] > 0.5 > synth.BACK_ALBEDO[0]


def test_texture_seen_from_front_and_back(mesh, texture):
    colour, points = hit_colours(mesh, texture, (0.0, 1.25, 5.0), (0, 0, -1))
    assert tuple(colour[0]) == synth.FRONT_SRGB8 and points[0, 2] > 0
    assert tuple(colour[-1]) == synth.BACK_SRGB8 and points[-1, 2] < 0
    colour, _ = hit_colours(mesh, texture, (0.0, 1.25, -5.0), (0, 0, 1))
    assert tuple(colour[0]) == synth.BACK_SRGB8
    # The marker is on the person's left (+X) and not on the mirrored spot: catches u or x flips.
    assert tuple(hit_colours(mesh, texture, (0.115, 1.33, 5.0), (0, 0, -1))[0][0]) == synth.MARKER_SRGB8
    assert tuple(hit_colours(mesh, texture, (-0.115, 1.33, 5.0), (0, 0, -1))[0][0]) == synth.FRONT_SRGB8


def test_forearm_occludes_the_torso(mesh, texture):
    x, y, _ = (np.array(synth.FOREARM_ELBOW) + synth.FOREARM_WRIST) / 2
    colour, points = hit_colours(mesh, texture, (x, y, 5.0), (0, 0, -1))
    z = points[:, 2]
    assert len(z) >= 4
    # forearm front and back (skin), a gap of a few cm, then torso front (red) and back (blue)
    assert all(tuple(c) not in (synth.FRONT_SRGB8, synth.BACK_SRGB8) for c in colour[:2])
    assert tuple(colour[2]) == synth.FRONT_SRGB8 and tuple(colour[-1]) == synth.BACK_SRGB8
    assert 0.02 < z[1] - z[2] < 0.08


@pytest.mark.parametrize("width", [128, 64])
def test_hdri(tmp_path, width):
    path = synth.write_synth_hdri(tmp_path / "sky.exr", width=width)
    f = OpenEXR.File(str(path))
    assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION
    rgb = f.channels()["RGB"].pixels
    assert rgb.shape == (width // 2, width, 3) and rgb.dtype == np.float32
    assert np.isfinite(rgb).all() and (rgb >= 0).all()
    assert rgb.max() >= 100 * np.median(rgb)
    lum = rgb.mean(-1)
    upper, lower = lum[: width // 4], lum[width // 4:]
    assert np.median(upper) > 2 * np.median(lower)   # sky above the horizon is brighter
    # The peak is where sun_direction says, in Mitsuba's envmap convention (row 0 = +Y,
    # centre column = +Z): up in the sky, in front of the person.
    r, c = np.unravel_index(np.argmax(lum), lum.shape)
    theta, phi = np.pi * (r + 0.5) / (width // 2), 2 * np.pi * (c + 0.5) / width
    d = np.array([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)])
    assert d[1] > 0.5 and d[2] > 0.3
    assert d @ synth.sun_direction(0) > np.cos(np.radians(8))


def test_write_synth_inputs_layout(tmp_path):
    scans, hdri = synth.write_synth_inputs(tmp_path)
    assert scans == tmp_path / "scans" and hdri == tmp_path / "hdri"
    assert {p.name for p in (scans / "synth_person").iterdir()} == {"synth_person.obj", "synth_person.mtl", "albedo.png"}
    assert (hdri / "synth_sky.exr").is_file()
