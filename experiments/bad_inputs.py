"""Bad inputs of every kind the loaders refuse or skip, for the fault-injection job and its tests.

Each writer makes one broken scan entry or HDRI file, as a messy download would, and returns what
the job must do with it: ``("failed", words)`` (a manifest failure whose reason contains
`words`) or ``("skipped", words)`` (an ``inputs.skipped`` entry whose reason contains them).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR
import trimesh

from dataprep.synth import write_synth_hdri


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
