"""A procedural textured person and a procedural HDRI, so the demo and CI need no downloads.

The person is a union of smooth closed surfaces of revolution (ellipsoids, a superellipsoid
torso, capsules), each watertight and outward-oriented (counter-clockwise seen from outside),
concatenated without booleans. Canonical frame: right-handed, metres, +Y up, the person faces
+Z, feet at y = 0, head top at y = HEIGHT_M. The person's right side is -X.

The right arm is bent so that its forearm lies in front of the torso (+Z) with a gap of about
3.5-5 cm: rays from a front camera cross forearm front, forearm back, torso front, torso back.
That exercises the back maps (farthest hit) and self-occlusion.

Texture: a 256x256 atlas, one flat-coloured cell per part. Every part's UVs stay 2 texels
inside its painted cell, so bilinear lookups never mix in a neighbour's colour and albedo
tests can check exact values. The torso's front half (outward normal z > 0) and back half
(z < 0) are separate UV patches with the seam on the x-axis meridians (z = 0), where the
OBJ uses distinct `vt` indices for the same `v`. A yellow marker sits on the upper front of
the torso on the person's left (+X) so mirrored textures or flipped v show up in previews.
UVs follow OBJ: v = 0 at the bottom row of the image.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR
import trimesh
from PIL import Image

from dataprep.format.colour import srgb_to_linear

HEIGHT_M = 1.75

FRONT_SRGB8 = (200, 60, 50)     # torso front: red
BACK_SRGB8 = (40, 80, 200)      # torso back: blue
MARKER_SRGB8 = (240, 210, 30)   # yellow square, upper front torso on the person's left (+X)
HAIR_SRGB8 = (50, 35, 25)
LEGS_SRGB8 = (70, 70, 82)       # trousers; the seed adds per-texel noise here
SHOES_SRGB8 = (30, 30, 30)
UNUSED_SRGB8 = (255, 0, 255)    # magenta outside every cell: UV bugs become obvious
SKIN_PALETTE_SRGB8 = ((224, 172, 140), (198, 134, 102), (141, 85, 54))  # picked by seed

FRONT_ALBEDO = tuple(float(c) for c in srgb_to_linear(np.array(FRONT_SRGB8) / 255.0))
BACK_ALBEDO = tuple(float(c) for c in srgb_to_linear(np.array(BACK_SRGB8) / 255.0))

# Right forearm (person's right = -X): capsule axis from elbow to wrist, and its radius.
FOREARM_ELBOW = (-0.24, 1.10, 0.12)
FOREARM_WRIST = (0.00, 1.10, 0.20)
ARM_RADIUS = 0.042

TEXTURE_SIZE = 256
_CELL = 32      # atlas cell size in texels for every part except the torso halves
_INSET = 2      # texels between a UV patch and its cell border (bilinear footprint + margin)
_AROUND = 48    # vertices per ring for limbs and head; the torso uses twice as many

SUN_PEAK = 500.0            # sun radiance at its centre; the sky is ~0.3-1
SUN_SIGMA_DEG = 3.0         # Gaussian angular width of the sun blob


# ---------------------------------------------------------------------------------- geometry

def _lathe(rho, height, a, c, around, patches, tex=TEXTURE_SIZE):
    """Surface of revolution about the local y-axis, rows listed bottom to top.

    Ring i has radius (a * rho[i], c * rho[i]) in x and z at y = height[i]; the first and last
    rows are poles (one vertex each). Column j sits at azimuth w = 2 pi j / around, measured
    from +X towards +Z, so columns 0..around/2 are the z >= 0 half.
    patches: [(j0, j1, (x0, y0, x1, y1))]: columns j0..j1 map linearly onto that texel
    rectangle (image coordinates, top row 0); row 0 maps to its bottom edge.
    Returns vertices (V, 3), faces (F, 3), uv (T, 2), face_uv (F, 3).
    """
    n = len(rho) - 1
    w = 2 * np.pi * np.arange(around) / around
    rings = [np.stack([a * rho[i] * np.cos(w), np.full(around, height[i]), c * rho[i] * np.sin(w)], 1)
             for i in range(1, n)]
    verts = np.concatenate([[[0.0, height[0], 0.0]], *rings, [[0.0, height[n], 0.0]]])

    def vid(i, j):
        return 0 if i == 0 else len(verts) - 1 if i == n else 1 + (i - 1) * around + j % around

    uv, faces, face_uv = [], [], []
    for j0, j1, (x0, y0, x1, y1) in patches:
        base, cols = len(uv), j1 - j0 + 1
        for i in range(n + 1):
            for j in range(j0, j1 + 1):
                x = x0 + (x1 - x0) * (j - j0) / (j1 - j0)
                y = y1 - (y1 - y0) * i / n
                uv.append((x / tex, 1.0 - y / tex))   # OBJ convention: v = 0 at the bottom row

        def tid(i, j):
            return base + i * cols + (j - j0)

        for i in range(n):
            for j in range(j0, j1):
                # Quad (i,j) (i,j+1) (i+1,j+1) (i+1,j): stepping up then around gives
                # (+y) x (+w) = outward, so these two triangles are counter-clockwise outside.
                corners = [((i, j), (i + 1, j), (i + 1, j + 1)), ((i, j), (i + 1, j + 1), (i, j + 1))]
                for k, tri in enumerate(corners):
                    if (k == 0 and i == n - 1) or (k == 1 and i == 0):
                        continue   # the half of the quad that collapses onto a pole
                    faces.append([vid(*p) for p in tri])
                    face_uv.append([tid(*p) for p in tri])
    return verts, np.array(faces), np.array(uv), np.array(face_uv)


def _inset(cell):
    x0, y0, x1, y1 = cell
    return (x0 + _INSET, y0 + _INSET, x1 - _INSET, y1 - _INSET)


def _cell(col, row):
    """Atlas cell for a small part: an 8x4 grid of 32-texel cells below the torso halves."""
    x0, y0 = col * _CELL, 128 + row * _CELL
    return (x0, y0, x0 + _CELL, y0 + _CELL)


TORSO_FRONT_CELL = (0, 0, 128, 128)
TORSO_BACK_CELL = (128, 0, 256, 128)
_PART_CELLS = {  # name -> atlas cell, and the colour it is painted with
    "head": _cell(0, 0), "neck": _cell(1, 0),
    "upper_arm_r": _cell(2, 0), "forearm_r": _cell(3, 0), "hand_r": _cell(4, 0),
    "arm_l": _cell(5, 0), "hand_l": _cell(6, 0),
    "leg_r": _cell(0, 1), "leg_l": _cell(1, 1), "foot_r": _cell(2, 1), "foot_l": _cell(3, 1),
    "backpack": _cell(4, 1), "bun": _cell(5, 1),
}
# Ambiguous back modes (issue 6): a backpack hidden behind the torso from the front (narrower and
# shorter than the torso's silhouette), and the back colour. Front geometry and colours never change.
BACKPACK_CENTRE = (0.0, 1.17, -0.13)    # metres; the torso's back surface is at z = -0.11
BACKPACK_RADII = (0.13, 0.22, 0.09)     # x, y, z half-extents: inside the torso silhouette (0.17, 0.30)
BACK_MODES_SRGB8 = {"blue": BACK_SRGB8, "red": FRONT_SRGB8}
# Every ambiguous person wears a hair bun that the head hides from the front and that reaches
# further back than the backpack, so that all four share one bounding box: the canonical frame
# is centred on the box and the camera frames its sphere, and a box that grew with the backpack
# would shift and scale the front image and give the mode away.
BUN_CENTRE = (0.0, HEIGHT_M - 0.105, -0.15)   # the back of the head is at z = -0.10
BUN_RADII = (0.05, 0.05, 0.085)                # reaches z = -0.235, beyond the pack's -0.22


def _ellipsoid_profile(b, rows):
    eta = np.linspace(-np.pi / 2, np.pi / 2, rows + 1)
    return np.cos(eta), b * np.sin(eta)


def _torso_profile(b, rows, e=0.5):
    """Superellipse profile |rho|^(2/e) + |y/b|^(2/e) = 1: straight flanks, rounded shoulders."""
    eta = np.linspace(-np.pi / 2, np.pi / 2, rows + 1)
    return np.abs(np.cos(eta)) ** e, b * np.sign(np.sin(eta)) * np.abs(np.sin(eta)) ** e


def _capsule_profile(r, length, cap_rows=8, body_rows=8):
    low = np.linspace(-np.pi / 2, 0, cap_rows + 1)
    high = np.linspace(0, np.pi / 2, cap_rows + 1)
    body = np.linspace(-length / 2, length / 2, body_rows + 1)[1:-1]
    rho = np.concatenate([np.cos(low), np.ones(len(body)), np.cos(high)])
    y = np.concatenate([r * np.sin(low) - length / 2, body, r * np.sin(high) + length / 2])
    return rho, y


def _place(verts, centre, axis=(0.0, 1.0, 0.0)):
    """Rotate local +Y onto axis (a proper rotation, so winding stays outward) and translate."""
    rot = trimesh.geometry.align_vectors([0.0, 1.0, 0.0], np.asarray(axis, float))[:3, :3]
    return verts @ rot.T + np.asarray(centre, float)


def _body_parts(backpack: bool = False, bun: bool = False):
    """[(name, vertices, faces, uv, face_uv)] of the person, in the canonical frame."""
    parts = []

    def add(name, rho, height, a, c, centre, axis=(0, 1, 0), patches=None, around=_AROUND):
        patches = patches or [(0, around, _inset(_PART_CELLS[name]))]
        v, f, uv, fuv = _lathe(rho, height, a, c, around, patches)
        parts.append((name, _place(v, centre, axis), f, uv, fuv))

    def capsule(name, p, q, r):
        p, q = np.asarray(p, float), np.asarray(q, float)
        rho, y = _capsule_profile(r, np.linalg.norm(q - p))
        add(name, rho, y, r, r, (p + q) / 2, q - p)

    # Torso: superellipsoid, half-width 0.17, half-depth 0.11, y in [0.85, 1.45]. Twice the
    # ring density; columns 0..T/2 (z >= 0) are the front patch, T/2..T the back patch.
    t = 2 * _AROUND
    add("torso", *_torso_profile(0.30, 48), 0.17, 0.11, (0, 1.15, 0), around=t,
        patches=[(0, t // 2, _inset(TORSO_FRONT_CELL)), (t // 2, t, _inset(TORSO_BACK_CELL))])
    add("head", *_ellipsoid_profile(0.115, 32), 0.09, 0.10, (0, HEIGHT_M - 0.115, 0))
    capsule("neck", (0, 1.40, 0), (0, 1.58, 0), 0.05)
    # Right arm (-X): shoulder -> elbow beside the torso -> wrist in front of the chest.
    capsule("upper_arm_r", (-0.20, 1.38, 0.0), FOREARM_ELBOW, ARM_RADIUS)
    capsule("forearm_r", FOREARM_ELBOW, FOREARM_WRIST, ARM_RADIUS)
    along = np.subtract(FOREARM_WRIST, FOREARM_ELBOW) / np.linalg.norm(np.subtract(FOREARM_WRIST, FOREARM_ELBOW))
    add("hand_r", *_ellipsoid_profile(0.05, 16), 0.05, 0.05, np.add(FOREARM_WRIST, 0.05 * along))
    # Left arm (+X) hangs straight, slightly away from the body.
    capsule("arm_l", (0.20, 1.38, 0.0), (0.27, 0.88, 0.0), ARM_RADIUS)
    add("hand_l", *_ellipsoid_profile(0.05, 16), 0.05, 0.05, (0.28, 0.83, 0.0))
    for side, x in (("r", -0.09), ("l", 0.09)):
        capsule(f"leg_{side}", (x, 0.08, 0.0), (x, 0.92, 0.0), 0.07)
        # Feet point forwards (+Z); their bottom pole is exactly y = 0.
        add(f"foot_{side}", *_ellipsoid_profile(0.04, 16), 0.05, 0.12, (x, 0.04, 0.05))
    if backpack:
        rx, ry, rz = BACKPACK_RADII
        add("backpack", *_ellipsoid_profile(ry, 24), rx, rz, BACKPACK_CENTRE)
    if bun:
        rx, ry, rz = BUN_RADII
        add("bun", *_ellipsoid_profile(ry, 16), rx, rz, BUN_CENTRE)
    return parts


# ----------------------------------------------------------------------------------- texture

def _paint_atlas(seed, back_srgb8=BACK_SRGB8, backpack: bool = False, bun: bool = False):
    rng = np.random.default_rng(seed)
    skin = SKIN_PALETTE_SRGB8[rng.integers(len(SKIN_PALETTE_SRGB8))]
    img = np.empty((TEXTURE_SIZE, TEXTURE_SIZE, 3), np.uint8)
    img[:] = UNUSED_SRGB8

    def fill(cell, colour):
        x0, y0, x1, y1 = cell
        img[y0:y1, x0:x1] = colour

    fill(TORSO_FRONT_CELL, FRONT_SRGB8)
    fill(TORSO_BACK_CELL, back_srgb8)
    for name, cell in _PART_CELLS.items():
        if name == "backpack":
            if backpack:  # otherwise the cell stays unused (magenta), as in the plain person's atlas
                fill(cell, back_srgb8)
            continue
        if name == "bun":
            if bun:
                fill(cell, HAIR_SRGB8)
            continue
        fill(cell, SHOES_SRGB8 if name.startswith("foot") else skin)
    for name in ("leg_r", "leg_l"):   # denim-like texel noise: a texture, not just a colour
        x0, y0, x1, y1 = _PART_CELLS[name]
        noise = rng.integers(-10, 11, size=(y1 - y0, x1 - x0, 1))
        img[y0:y1, x0:x1] = np.clip(np.array(LEGS_SRGB8) + noise, 0, 255)
    x0, y0, x1, y1 = _PART_CELLS["head"]
    img[y0:y0 + (y1 - y0) // 3, x0:x1] = HAIR_SRGB8   # top third of the head's rows
    # Marker: front-patch columns at azimuth ~[0.55, 1.0] rad (+X side) and rows in the upper
    # chest (~y 1.29-1.38 m). Front patch texel x = 2 + 124 * w / pi; row 0 (bottom) is y = 126.
    img[40:56, 24:42] = MARKER_SRGB8
    return img


# ---------------------------------------------------------------------------------- writers

def write_synth_person(folder: Path, *, seed: int = 0, back_srgb8=BACK_SRGB8, backpack: bool = False,
                       bun: bool = False) -> Path:
    """Write synth_person.obj/.mtl and albedo.png into folder; return the OBJ path.

    Byte-identical for the same arguments. The seed picks the skin tone and the trouser noise;
    ``back_srgb8`` colours the torso's back (and the backpack), ``backpack`` adds a pack that the
    torso hides from a front camera, ``bun`` a hair bun behind the head (see BUN_CENTRE). The front
    never changes.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(_paint_atlas(seed, tuple(back_srgb8), backpack, bun)).save(folder / "albedo.png")
    (folder / "synth_person.mtl").write_text(
        "newmtl synth_person\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd albedo.png\n")

    lines = ["# procedural person (dataprep.synth.procedural): metres, +Y up, facing +Z",
             "mtllib synth_person.mtl", "o synth_person", "usemtl synth_person"]
    v_off = t_off = 0
    for name, v, f, uv, fuv in _body_parts(backpack, bun):
        lines.append(f"g {name}")
        lines += ["v %.6f %.6f %.6f" % tuple(p) for p in v]
        lines += ["vt %.6f %.6f" % tuple(p) for p in uv]
        lines += ["f %d/%d %d/%d %d/%d" % (a + 1, ta + 1, b + 1, tb + 1, c + 1, tc + 1)
                  for (a, b, c), (ta, tb, tc) in zip(f + v_off, fuv + t_off)]
        v_off, t_off = v_off + len(v), t_off + len(uv)
    path = folder / "synth_person.obj"
    path.write_text("\n".join(lines) + "\n")
    return path


def hdri_directions(width: int) -> np.ndarray:
    """(H, W, 3) unit directions of the pixel centres of a width x width/2 equirect map.

    Mitsuba's envmap convention: row 0 is straight up (+Y), the centre column looks along +Z
    (where the person faces), column u in [0, 1) has azimuth phi = 2 pi u with
    d = (sin phi sin theta, cos theta, -cos phi sin theta), theta = pi v.
    """
    h = width // 2
    theta = np.pi * (np.arange(h) + 0.5) / h
    phi = 2 * np.pi * (np.arange(width) + 0.5) / width
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)], -1)


def sun_direction(seed: int = 0) -> np.ndarray:
    """Unit direction towards the sun: 50 deg up, in front (+Z), up to 40 deg to either side."""
    az = np.radians(np.random.default_rng(seed).uniform(-40.0, 40.0))
    el = np.radians(50.0)
    return np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])


def write_synth_hdri(path: Path, *, width: int = 128, seed: int = 0) -> Path:
    """Write a width x width/2 float32 RGB equirect EXR (ZIP): sky, ground and a small sun."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    d = hdri_directions(width)
    up = d[..., 1:2]
    # Sky: warm bright horizon blending into a blue zenith; ground: dim and brownish.
    horizon, zenith = np.array([1.0, 0.95, 0.9]), np.array([0.25, 0.45, 1.0])
    s = np.sqrt(np.clip(up, 0.0, 1.0))
    sky = (1 - s) * horizon + s * zenith
    ground = np.array([0.16, 0.13, 0.10]) * np.ones_like(sky)
    rgb = np.where(up > 0, sky, ground)
    # Sun: Gaussian in angle; at least one pixel wide so small maps still contain its peak.
    sigma = max(np.radians(SUN_SIGMA_DEG), 2 * np.pi / width)
    angle = np.arccos(np.clip(d @ sun_direction(seed), -1.0, 1.0))
    rgb = rgb + SUN_PEAK * np.exp(-0.5 * (angle / sigma) ** 2)[..., None] * np.array([1.0, 0.93, 0.82])
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.ascontiguousarray(rgb, dtype=np.float32)}) as f:
        f.write(str(path))
    return path


def write_synth_inputs(root: Path, *, seed: int = 0, ambiguous: bool = False) -> tuple[Path, Path]:
    """root/scans/synth_person/... (or the four ambiguous people) and root/hdri/synth_sky.exr;
    returns (scans_dir, hdri_dir)."""
    root = Path(root)
    scans, hdri = root / "scans", root / "hdri"
    if ambiguous:
        write_ambiguous_scans(scans, seed=seed)
    else:
        write_synth_person(scans / "synth_person", seed=seed)
    write_synth_hdri(hdri / "synth_sky.exr", seed=seed)
    return scans, hdri


def write_ambiguous_scans(root: Path, *, seed: int = 0) -> list[Path]:
    """Four people whose front is identical and whose back comes in two geometry modes (plain,
    backpack) and two colour modes (blue, red): root/back_<plain|pack>_<blue|red>/. A front image
    carries no information about which mode the back is."""
    paths = []
    for shape in ("plain", "pack"):
        for colour, srgb8 in BACK_MODES_SRGB8.items():
            paths.append(write_synth_person(Path(root) / f"back_{shape}_{colour}", seed=seed, back_srgb8=srgb8,
                                            backpack=shape == "pack", bun=True))
    return paths
