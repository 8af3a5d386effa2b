"""Meshes a messy real collection contains and that once broke the geometry maps (issue 14).

Each is exact in closed form, so tests and benchmarks/watertight.py can check every pixel:

- a UV sphere (latitude-longitude rings, trimesh's ``uv_sphere``) with its poles on the Z axis:
  seen along the pole, the pixel rays on the image diagonals pass through its meridian edges;
- a box whose faces are axis-aligned grids (midpoint subdivisions of a 1 m cube's triangles, so
  every vertex sits on a multiple of 2^-7 m): under an axis-aligned orthographic camera whose
  pixel pitch is a power of two, every pixel ray passes through a vertex or along an edge;
- a thin two-sided sheet: one rectangle in both windings (the two sides of a cloth panel);
- a box with 8 shared corner vertices: each corner belongs to three faces at 90 degrees, so
  vertex normals averaged per vertex would bend every face's shading towards its corners.

`write_adversarial_scans` writes them as vertex-coloured PLY scans (1.6 m tall, +Y up, facing
+Z) for the job pipeline: the sphere's poles then lie on the canonical facing axis, so the front
and back views of a job look along them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

GRID_LEVELS = 7       # midpoint subdivisions of the grid box: cells of 2^-7 of its side


def uv_sphere(radius: float, rings: int = 192, segments: int = 384) -> trimesh.Trimesh:
    """A latitude-longitude sphere with its poles at (0, 0, +-radius)."""
    return trimesh.creation.uv_sphere(radius=radius, count=[rings, segments])


def grid_box(side: float = 1.0, depth: float = 0.5, levels: int = GRID_LEVELS) -> trimesh.Trimesh:
    """A closed box side x side x depth (centred, watertight, outward) whose faces are grids of
    cells side / 2^levels (x, y) and depth / 2^levels (z), each cell split along one diagonal."""
    mesh = trimesh.creation.box(extents=(side, side, depth))
    for _ in range(levels):
        mesh = mesh.subdivide()
    mesh.merge_vertices()
    return mesh


def two_sided_sheet(width: float = 0.8, height: float = 1.6) -> trimesh.Trimesh:
    """A rectangle in the plane z = 0 with both windings: its faces seen from +Z and from -Z."""
    x, y = width / 2, height / 2
    vertices = np.array([[-x, -y, 0], [x, -y, 0], [x, y, 0], [-x, y, 0]], np.float64)
    front = np.array([[0, 1, 2], [0, 2, 3]])
    return trimesh.Trimesh(vertices, np.concatenate([front, front[:, ::-1]]), process=False)


def shared_corner_box(extents=(0.6, 1.6, 0.4)) -> trimesh.Trimesh:
    """A box of 8 vertices and 12 triangles: every corner shared by the three faces meeting there."""
    return trimesh.creation.box(extents=extents)


def _write_ply(mesh: trimesh.Trimesh, path: Path, colour_srgb8) -> Path:
    coloured = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False,
                               vertex_colors=np.tile([*colour_srgb8, 255], (len(mesh.vertices), 1)))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(coloured.export(file_type="ply"))
    return path


def write_adversarial_scans(root: Path) -> list[Path]:
    """The adversarial meshes as scan folders under `root` (one PLY each), 1.6 m tall."""
    root = Path(root)
    height = 1.6
    meshes = {
        "uv_sphere_pole": uv_sphere(height / 2),
        "grid_box": grid_box(side=height, depth=height / 2),
        "two_sided_sheet": two_sided_sheet(height / 2, height),
        "shared_corner_box": shared_corner_box((0.6, height, 0.4)),
    }
    colours = {"uv_sphere_pole": (200, 60, 50), "grid_box": (60, 160, 90), "two_sided_sheet": (40, 80, 200),
               "shared_corner_box": (180, 170, 60)}
    return [_write_ply(mesh, root / name / f"{name}.ply", colours[name]) for name, mesh in meshes.items()]
