"""Shading normals: one per face corner, smooth across UV seams and shallow edges, split at creases.

The rule: the normal of a face corner (face f at position p) is the normalised, area-weighted
sum of the normals of the faces incident at p (at every vertex there, so the duplicated vertices
of a UV seam smooth across it) whose unit normal lies within ``CREASE_ANGLE_DEG`` of f's own. A
box keeps flat faces whether its 8 corners are shared by all faces or written once per face, and
a cylinder keeps flat caps on smooth sides. The rule reads positions and faces only, never which
vertex a corner uses, so cleaning (which merges vertices with equal position and UV) cannot
change it.

Mitsuba meshes carry one normal per vertex, so a vertex whose corners get different normals is
split: one vertex per distinct (vertex, corner normal). Vertex 0..V-1 keep their index (and the
normal of their first corner), new vertices are appended, and faces keep their order, so a mesh
without creases goes to Mitsuba exactly as it came. The scene builder renders the split mesh and
the point sampler interpolates the same normals over the same faces, so point normals equal the
rendered ones.

Computed in numpy with sequential accumulation (np.bincount), not by Mitsuba, whose parallel
accumulation is not bit-identical from run to run (docs/format.md, "Normals"), so renders are reproducible.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataprep.inputs.scan import Scan

CREASE_ANGLE_DEG = 60.0  # faces meeting at a sharper angle keep separate normals (a box stays flat)
SMOOTH_CONE_DEG = CREASE_ANGLE_DEG / 2 - 1.0  # see _corner_normals' shortcut
FALLBACK = np.array([0.0, 0.0, 1.0])  # the normal of a vertex that no face with area uses


@dataclass(frozen=True)
class ShadingNormals:
    """A mesh's crease-split vertices and their shading normals."""

    source: np.ndarray   # (V', ) int64: the original vertex each split vertex copies; first 0..V-1
    faces: np.ndarray    # (F, 3) int64: the original faces, in order, indexing the split vertices
    normals: np.ndarray  # (V', 3) float64: unit shading normal of each split vertex

    def fits(self, faces: np.ndarray) -> bool:
        """Whether these are the normals of a mesh with these faces (same order and corners)."""
        faces = np.asarray(faces)
        return faces.shape == self.faces.shape and np.array_equal(self.source[self.faces], faces)

    def split(self, scan: Scan) -> Scan:
        """``scan`` with its vertices split: positions, UVs and vertex colours copied along."""
        if not self.fits(scan.faces) or self.source.max(initial=-1) >= len(scan.vertices):
            raise ValueError(f"normals were computed for another mesh than scan {scan.scan_id}")
        take = lambda a: None if a is None else np.asarray(a)[self.source]  # noqa: E731
        return scan.with_geometry(take(scan.vertices), self.faces, uv=take(scan.uv),
                                  vertex_colors=take(scan.vertex_colors))


def shading_normals(vertices: np.ndarray, faces: np.ndarray) -> ShadingNormals:
    """The crease-split shading normals of a triangle mesh (the rule in the module docstring)."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    corner_normal, has_area = _corner_normals(vertices, faces)
    return _split(len(vertices), faces, corner_normal, has_area)


def _corner_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3F, 3) unit normal of every face corner, and (3F,) whether its face has area."""
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area
    length = np.linalg.norm(face_n, axis=1)
    face_unit = face_n / np.maximum(length, 1e-300)[:, None]
    n_corners = faces.size
    corner_face = np.repeat(np.arange(len(faces)), 3)
    _, position = np.unique(vertices, axis=0, return_inverse=True)
    corner_position = position.ravel()[faces.ravel()]
    n_positions = int(position.max(initial=-1)) + 1
    # Sum of all face normals at each position, in corner order: every corner's normal where no
    # two faces at its position meet at the crease angle or more.
    total = np.stack([np.bincount(corner_position, weights=face_n[corner_face, k], minlength=n_positions)
                      for k in range(3)], axis=1)
    acc = total[corner_position]
    # Shortcut (most positions): faces all within half the crease angle (less a margin for
    # rounding) of their mean meet each other at less than the crease angle, so the pairwise rule
    # below would keep them all and add them in the same order: the same bits.
    mean = total / np.maximum(np.linalg.norm(total, axis=1, keepdims=True), 1e-300)
    near_mean = (face_unit[corner_face] * mean[corner_position]).sum(axis=1) > np.cos(np.radians(SMOOTH_CONE_DEG))
    creased = np.zeros(n_positions, bool)
    creased[corner_position[~near_mean]] = True
    corners = np.flatnonzero(creased[corner_position])
    if len(corners):
        # Pair each such corner with every corner at its position (its own included), in corner order.
        order = np.argsort(corner_position, kind="stable")
        sorted_position = corner_position[order]
        start = np.searchsorted(sorted_position, corner_position[corners], side="left")
        count = np.searchsorted(sorted_position, corner_position[corners], side="right") - start
        pair_corner = np.repeat(corners, count)
        offsets = np.arange(len(pair_corner)) - np.repeat(np.cumsum(count) - count, count)
        pair_face = corner_face[order[np.repeat(start, count) + offsets]]
        cos = (face_unit[pair_face] * face_unit[corner_face[pair_corner]]).sum(axis=1)
        keep = cos > np.cos(np.radians(CREASE_ANGLE_DEG))
        acc[corners] = np.stack([np.bincount(pair_corner[keep], weights=face_n[pair_face[keep], k],
                                             minlength=n_corners) for k in range(3)], axis=1)[corners]
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    corner_normal = np.where(norm > 0, acc / np.maximum(norm, 1e-300), FALLBACK)
    return corner_normal, (length > 0)[corner_face]


def _split(n_vertices: int, faces: np.ndarray, corner_normal: np.ndarray, has_area: np.ndarray) -> ShadingNormals:
    """One vertex per distinct (vertex, corner normal); corners of zero-area faces split nothing."""
    corner_vertex = faces.ravel()
    normals = np.tile(FALLBACK, (n_vertices, 1))
    usable = np.flatnonzero(has_area)
    used, first = np.unique(corner_vertex[usable], return_index=True)
    normals[used] = corner_normal[usable[first]]           # each vertex: its first corner's normal
    differs = has_area & (corner_normal != normals[corner_vertex]).any(axis=1)
    split_faces = corner_vertex.copy()
    source = np.arange(n_vertices)
    if differs.any():
        corners = np.flatnonzero(differs)
        # + 0.0 turns -0.0 into 0.0, so that equal normals are equal bits.
        key = np.column_stack([corner_vertex[corners], (corner_normal[corners] + 0.0).view(np.int64)])
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(len(first))  # new vertices in corner order
        split_faces[corners] = n_vertices + rank[inverse.ravel()]
        firsts = corners[np.sort(first)]
        source = np.concatenate([source, corner_vertex[firsts]])
        normals = np.concatenate([normals, corner_normal[firsts]])
    return ShadingNormals(source, split_faces.reshape(-1, 3), normals)
