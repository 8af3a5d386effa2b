"""Bad inputs of every kind the loaders refuse or skip, for the fault-injection job and its tests.

Each writer makes one broken scan entry or HDRI file, as a messy download would, and returns what
the job must do with it: ``("failed", words)`` (a manifest failure whose reason contains
`words`) or ``("skipped", words)`` (an ``inputs.skipped`` entry whose reason contains them).
`words` is a string, or a tuple of alternatives of which one must appear (where more than one
rule may rightly refuse the input first, e.g. the memory budget's estimate or the limit behind it).

The hostile inputs of issue 23 follow the issue-15 kinds: declared counts and sizes that exhaust a
worker's memory (`HOSTILE_SCAN_FAULTS`, `write_huge_texture_scan`, `write_huge_hdri`), files
outside the scan folder, folder trees deeper than any layout (`write_deep_tree`), and good scans
whose names no USTAR tar header holds (`LONG_NAMES`). They are kept apart from `SCAN_FAULTS` so
that tests/dataprep/inputs/test_inputs.py's set of kinds stays what it was.
"""
from __future__ import annotations

import json
import os
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import OpenEXR
import trimesh

from dataprep.synth.procedural import write_synth_hdri


def _ball() -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.8)
    mesh.apply_translation((0, 0.8, 0))
    return mesh


def _coloured(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False,
                           vertex_colors=np.tile([200, 150, 100, 255], (len(mesh.vertices), 1)))


def _obj_text(mesh: trimesh.Trimesh) -> str:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f} 0.8 0.6 0.4" for x, y, z in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


def _truncated_obj(folder: Path):
    text = _obj_text(_ball())
    (folder / "body.obj").write_text(text[: int(len(text) * 0.8)].rsplit(" ", 1)[0])   # cut inside a face record
    return "failed", "cut-off record"


def _cut_ply(folder: Path):
    data = _coloured(_ball()).export(file_type="ply")
    (folder / "body.ply").write_bytes(data[: int(len(data) * 0.7)])
    return "failed", "truncated"


def _cut_glb(folder: Path):
    data = trimesh.Scene(_coloured(_ball())).export(file_type="glb")
    (folder / "body.glb").write_bytes(data[: int(len(data) * 0.6)])
    return "failed", "truncated"


def _nan_vertices(folder: Path):
    _, rest = _obj_text(_ball()).split("\n", 1)          # the first vertex becomes NaN
    (folder / "body.obj").write_text("v nan 0.1 0.2 0.8 0.6 0.4\n" + rest)
    return "failed", "NaN or infinite"


def _no_albedo(folder: Path):
    (folder / "body.ply").write_bytes(_ball().export(file_type="ply"))
    return "failed", "no albedo"


def _missing_texture(folder: Path):
    mesh = _ball()
    uv = (mesh.vertices[:, :2] - mesh.vertices[:, :2].min(0)) / np.ptp(mesh.vertices[:, :2], axis=0)
    lines = ["mtllib body.mtl", "usemtl skin", *(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices),
             *(f"vt {u:.4f} {v:.4f}" for u, v in uv),
             *(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in mesh.faces)]
    (folder / "body.obj").write_text("\n".join(lines) + "\n")
    (folder / "body.mtl").write_text("newmtl skin\nmap_Kd skin_albedo.png\n")
    return "failed", "not found"


def _absurd_scale(folder: Path):
    mesh = _coloured(_ball())
    mesh.apply_scale(8.0)           # 12.8 units tall: none of m (0.3-3), cm (30-300), mm
    (folder / "body.ply").write_bytes(mesh.export(file_type="ply"))
    return "failed", "absurd scale"


def _bad_sidecar(folder: Path):
    (folder / "body.ply").write_bytes(_coloured(_ball()).export(file_type="ply"))
    (folder / "scan.toml").write_text('unit = "furlong"\n')
    return "failed", "key 'unit'"


def _two_meshes(folder: Path):
    for name in ("a.ply", "b.ply"):
        (folder / name).write_bytes(_coloured(_ball()).export(file_type="ply"))
    return "failed", "several meshes"


def _empty_folder(folder: Path):
    return "skipped", "empty folder"


def _fbx_only(folder: Path):
    (folder / "body.fbx").write_bytes(b"Kaydara FBX Binary  \x00" + bytes(64))
    return "skipped", "no mesh file"


SCAN_FAULTS = {"truncated_obj": _truncated_obj, "cut_ply": _cut_ply, "cut_glb": _cut_glb,
               "nan_vertices": _nan_vertices, "no_albedo": _no_albedo, "missing_texture": _missing_texture,
               "absurd_scale": _absurd_scale, "bad_sidecar": _bad_sidecar, "two_meshes": _two_meshes,
               "empty_folder": _empty_folder, "fbx_only": _fbx_only}
ROOT_FAULTS = {"archive.zip": ("skipped", "an archive"), ".DS_Store": ("skipped", "hidden")}


def write_bad_scan(root: Path, name: str, kind: str) -> tuple[str, str]:
    """A broken scan folder root/name of the given kind; returns (outcome, words of the reason)."""
    folder = Path(root) / name
    folder.mkdir(parents=True)
    return SCAN_FAULTS[kind](folder)


def write_root_junk(root: Path, name: str) -> tuple[str, str]:
    """A stray file directly in the scan root (an archive, a hidden file)."""
    (Path(root) / name).write_bytes(b"PK\x03\x04" + bytes(32) if name.endswith(".zip") else bytes(16))
    return ROOT_FAULTS[name]


def _write_exr(path: Path, rgb: np.ndarray) -> None:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.ascontiguousarray(rgb, np.float32)}) as exr:
        exr.write(str(path))


def write_bad_hdri(path: Path, kind: str, width: int = 64) -> tuple[str, str]:
    """A broken HDRI file of the given kind at `path` (.exr); returns (outcome, words of the reason)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sky = np.ones((width // 2, width, 3), np.float32)
    if kind == "random_bytes":
        path.write_bytes(np.random.default_rng(len(path.name)).bytes(4096))
        return "failed", "unreadable HDRI"
    if kind == "truncated_exr":
        write_synth_hdri(path, width=width)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        return "failed", "unreadable HDRI"
    if kind == "nan_pixels":
        sky[3, 5] = np.nan
        sky[4, 6, 1] = np.inf
        _write_exr(path, sky)
        return "failed", "NaN or infinite"
    if kind == "wrong_aspect":
        _write_exr(path, np.ones((width // 3, width, 3), np.float32))
        return "failed", "twice as wide"
    if kind == "black":
        _write_exr(path, np.zeros_like(sky))
        return "failed", "black"
    if kind == "negative":
        sky[2, 2] = -1.0
        _write_exr(path, sky)
        return "failed", "negative"
    raise ValueError(f"unknown HDRI fault {kind!r}")


HDRI_FAULTS = ("random_bytes", "truncated_exr", "nan_pixels", "wrong_aspect", "black", "negative")


# ------------------------------------------------------------------- issue 23: hostile inputs

def _uv_obj(folder: Path, map_kd: str) -> None:
    """A ball with UVs whose MTL names `map_kd` as its albedo texture."""
    mesh = _ball()
    uv = (mesh.vertices[:, :2] - mesh.vertices[:, :2].min(0)) / np.ptp(mesh.vertices[:, :2], axis=0)
    lines = ["mtllib body.mtl", "usemtl skin", *(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices),
             *(f"vt {u:.4f} {v:.4f}" for u, v in uv),
             *(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in mesh.faces)]
    (folder / "body.obj").write_text("\n".join(lines) + "\n")
    (folder / "body.mtl").write_text(f"newmtl skin\nmap_Kd {map_kd}\n")


def write_constant_png(path: Path, width: int, height: int, rgb=(180, 140, 120)) -> None:
    """A valid 8-bit RGB PNG of one colour, `width` x `height`, written row by row (a 12000² one is
    ~0.45 MB on disk and never 432 MB in memory): the first row Sub-filtered, the others Up."""
    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    deflate = zlib.compressobj(9)
    parts = [deflate.compress(b"\x01" + bytes(rgb) + bytes(3 * (width - 1)))]
    block, rows = b"\x02" + bytes(3 * width), height - 1
    for done in range(0, rows, 100):
        parts.append(deflate.compress(block * min(100, rows - done)))
    parts.append(deflate.flush())
    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
                           + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b""))


def _outside(folder: Path) -> Path:
    """A folder beside the scan root (what '../../elsewhere' reaches from a scan's MTL)."""
    elsewhere = folder.parent.parent / "elsewhere"
    elsewhere.mkdir(parents=True, exist_ok=True)
    return elsewhere


def _outside_mtl_relative(folder: Path):
    texture = _outside(folder) / f"{folder.name}_outside_albedo.png"
    write_constant_png(texture, 16, 16)
    _uv_obj(folder, f"../../elsewhere/{texture.name}")
    return "failed", texture.name              # a failure that names the outside file


def _outside_mtl_absolute(folder: Path):
    texture = _outside(folder) / f"{folder.name}_absolute_albedo.png"
    write_constant_png(texture, 16, 16)
    _uv_obj(folder, str(texture.resolve()))
    return "failed", texture.name


def _outside_sidecar(folder: Path):
    mesh = _outside(folder) / f"{folder.name}_outside.ply"
    mesh.write_bytes(_coloured(_ball()).export(file_type="ply"))
    (folder / "scan.toml").write_text(f'mesh = "{mesh.resolve()}"\n')
    return "failed", mesh.name


def _huge_accessor_glb(folder: Path):
    """Issue 23's 680-byte GLB: its POSITION accessor declares 1e9 vertices and has no bufferView
    (zeros by glTF 2.0), so a reader that trusts the count allocates 12-24 GB."""
    document = {"asset": {"version": "2.0", "generator": "fault injection (issue 23)"},
                "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": "body"}],
                "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "material": 0, "mode": 4}]}],
                "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.6, 0.4, 1.0]}}],
                "accessors": [{"componentType": 5126, "count": 1_000_000_000, "type": "VEC3",
                               "min": [-0.5, 0.0, -0.5], "max": [0.5, 1.8, 0.5]}]}
    text = json.dumps(document).encode()
    text += b" " * (680 - 20 - len(text))        # JSON chunk padded with spaces (valid JSON) to 680 bytes in all
    (folder / "body.glb").write_bytes(b"glTF" + struct.pack("<II", 2, 12 + 8 + len(text))
                                      + struct.pack("<I", len(text)) + b"JSON" + text)
    # Refused from its bytes (the count bound), or by the budget's estimate from the header.
    return "failed", ("accessor", "--worker-memory")


HOSTILE_SCAN_FAULTS = {"outside_mtl_relative": _outside_mtl_relative, "outside_mtl_absolute": _outside_mtl_absolute,
                       "outside_sidecar": _outside_sidecar, "huge_accessor_glb": _huge_accessor_glb}


def write_hostile_scan(root: Path, name: str, kind: str) -> tuple[str, str | tuple]:
    """A hostile scan folder root/name (HOSTILE_SCAN_FAULTS); returns (outcome, words of the reason)."""
    folder = Path(root) / name
    folder.mkdir(parents=True)
    return HOSTILE_SCAN_FAULTS[kind](folder)


def write_huge_texture_scan(folder: Path, side: int = 12000) -> tuple[str, tuple]:
    """An OBJ ball whose PNG albedo is side x side of one colour (12000²: 0.45 MB on disk, 432 MB as
    uint8, 1.7 GB as float32 linear RGB; under PIL's decompression-bomb error limit).

    Expected under a --worker-memory below its decoded size: a failure of this scan, refused by the
    budget's estimate from the PNG header or, should the estimate pass it, by the limit behind it
    (a MemoryError under RLIMIT_DATA, or a worker killed and charged to the scan)."""
    folder = Path(folder)
    folder.mkdir(parents=True)
    _uv_obj(folder, "body_albedo.png")
    write_constant_png(folder / "body_albedo.png", side, side)
    return "failed", ("--worker-memory", "out of memory", "killed by signal")


def write_huge_hdri(path: Path, width: int = 16384, value: float = 0.8) -> tuple[str, str]:
    """A valid constant equirectangular EXR, width x width/2, half floats, ZIP (16384x8192: 0.84 MB
    on disk, 1.6 GB as float32 RGB).

    Expected ("usable", "--worker-memory"): the job uses it (issue 23's target: a 16384x8192 map is
    checked and renders on a 24 GB machine with 2 workers), or, where the budget cannot hold it,
    refuses it by name before planning with the budget's words. Never a dead worker charged to the
    scans that drew it (measured at 16384x8192: docs/reliability.md)."""
    import OpenEXR
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.full((width // 2, width, 3), value, np.float16)}) as exr:
        exr.write(str(path))
    return "usable", "--worker-memory"


# Good scans whose folder names a USTAR header cannot hold (more than 100 bytes, or 91+ bytes of
# UTF-8 with the "_v000" key suffix and the member extension): their examples must be present.
LONG_NAMES = {"long_ascii_name": ("scan_long_name_" + "abcdefghij" * 11)[:120], "non_ascii_name": "\u00fc" * 46}


def write_deep_tree(root: Path, levels: int = 1200, leaf: str = "body.obj") -> Path:
    """A chain of `levels` nested folders `root/d/d/...` with one file `leaf` at the bottom, made
    level by level through directory descriptors (the whole path would pass PATH_MAX). Python 3.11's
    recursive walks (Path.rglob, os.walk, shutil.rmtree, so also pytest's tmp_path clean-up) fail at
    ~1,000 levels: remove it with `remove_deep_tree`."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    fd = os.open(root, os.O_RDONLY)
    try:
        for _ in range(levels):
            os.mkdir("d", dir_fd=fd)
            inner = os.open("d", os.O_RDONLY, dir_fd=fd)
            os.close(fd)
            fd = inner
        with open(os.open(leaf, os.O_WRONLY | os.O_CREAT, 0o644, dir_fd=fd), "w") as f:
            f.write("not reached\n")
    finally:
        os.close(fd)
    return root


def remove_deep_tree(root: Path) -> None:
    """rm -rf (iterative), where shutil.rmtree recurses and fails at ~1,000 levels."""
    if os.path.lexists(root):
        subprocess.run(["rm", "-rf", "--", str(root)], check=True)


# (entry, expectation) of a deep tree under --scans (a scan entry) and under --hdri (its folder at
# the 17th level is skipped; the entry's path starts with the tree's name).
DEEP_SCAN_TREE = ("deep_tree", ("skipped", "a deeper tree is not searched"))
DEEP_HDRI_TREE = ("deep_tree", ("skipped", "deeper than 16 levels"))
