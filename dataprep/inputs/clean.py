"""Mesh cleaning before rendering, and optional decimation to a face budget.

Cleaning is numpy rather than pymeshlab: pymeshlab's meshing_remove_duplicate_vertices merges
by position alone, keeping one of the per-vertex UVs (or colours) of the merged vertices, so it
would weld every UV seam and smear the texture across it. Here a vertex is a duplicate only
when its position AND its UV (or colour) are equal to an earlier one (as numbers: -0.0 == 0.0).

Decimation is pymeshlab's quadric edge collapse. With a texture it runs on a mesh welded by
position whose UVs live on the face corners (wedges), so that seams neither crack open nor
stop the collapse; afterwards vertices are split again wherever corners disagree.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pymeshlab

from dataprep.inputs.scan import Scan, ScanError

ZERO_AREA = 1e-12   # faces with area below this times the bounding-box diagonal squared
WARN_REMOVED_FRACTION = 0.01   # cleaning that removes more faces than this warns (notes, job summary)
WARNING = "warning:"           # notes that start so are counted in the job's summary and manifest


def clean_scan(scan: Scan, max_faces: int | None = None) -> Scan:
    """A new Scan without duplicate vertices, degenerate or duplicate faces and unreferenced
    vertices, decimated to at most `max_faces` faces when given; counts go to `notes`."""
    if max_faces is not None and max_faces < 1:
        raise ValueError(f"max_faces must be at least 1, not {max_faces}")
    vertices = np.asarray(scan.vertices, dtype=np.float64)
    faces, attribute = np.asarray(scan.faces, dtype=np.int64), _attribute(scan)

    # Duplicate vertices: equal position and UV/colour; the first occurrence survives.
    key = vertices if attribute is None else np.hstack([vertices, attribute])
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    keep = np.sort(first)
    remap = np.empty(len(first), dtype=np.int64)
    remap[np.argsort(first)] = np.arange(len(first))
    faces = remap[inverse.reshape(-1)][faces]
    vertices, attribute = vertices[keep], None if attribute is None else attribute[keep]
    merged = len(scan.vertices) - len(keep)

    # Degenerate faces: a repeated index, or (numerically) zero area.
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    diagonal = np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)) if len(vertices) else 0.0
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    good = ~repeated & (area > ZERO_AREA * diagonal ** 2)
    degenerate = int((~good).sum())
    faces = faces[good]

    # Duplicate faces: the same corners in the same cyclic order. The opposite winding is not a
    # duplicate: it is the other side of a two-sided sheet, which back views must still see.
    rolled = np.stack([np.roll(faces, -i, axis=1) for i in range(3)])       # (3, F, 3)
    cyclic = rolled[np.argmin(faces, axis=1), np.arange(len(faces))]
    _, first_face = np.unique(cyclic, axis=0, return_index=True)
    duplicates = len(faces) - len(first_face)
    faces = faces[np.sort(first_face)]

    vertices, faces, attribute, unreferenced = _drop_unreferenced(vertices, faces, attribute)
    if not len(faces):
        raise ScanError(scan.source, "empty mesh: every face is degenerate")
    notes = [f"clean: merged {merged} duplicate vertices, removed {degenerate} degenerate faces, "
             f"{duplicates} duplicate faces, {unreferenced} unreferenced vertices"]
    removed, before = degenerate + duplicates, len(scan.faces)
    if removed > WARN_REMOVED_FRACTION * before:
        # More than a scan's usual few slivers: a broken export or a mesh that is not what it seems.
        notes.append(f"{WARNING} cleaning removed {removed} of {before} faces ({removed / before:.1%}: "
                     f"{degenerate} degenerate, {duplicates} duplicate)")
    if max_faces is not None and len(faces) > max_faces:
        before = len(faces)
        vertices, faces, attribute = _decimate(vertices, faces, attribute, scan.uv is not None, max_faces)
        notes.append(f"decimated {before} -> {len(faces)} faces (pymeshlab quadric edge collapse"
                     f"{' with texture' if scan.uv is not None else ''}), {len(vertices)} vertices")
    uv = attribute if scan.uv is not None else None
    colours = attribute.astype(np.float32) if scan.vertex_colors is not None and scan.uv is None else None
    return replace(scan.with_geometry(vertices, faces, uv=uv, vertex_colors=colours),
                   notes=[*scan.notes, *notes])


def _attribute(scan: Scan) -> np.ndarray | None:
    """The per-vertex data that must stay with its vertex: UVs if any, else colours."""
    if scan.uv is not None:
        return np.asarray(scan.uv, dtype=np.float64)
    if scan.vertex_colors is not None:
        return np.asarray(scan.vertex_colors, dtype=np.float64)
    return None


def _drop_unreferenced(vertices, faces, attribute):
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    attribute = None if attribute is None else attribute[used]
    return vertices[used], remap[faces], attribute, int((~used).sum())


def _decimate(vertices, faces, attribute, textured: bool, max_faces: int):
    mesh_set = pymeshlab.MeshSet()
    if textured:
        mesh = pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32),
                              v_tex_coords_matrix=attribute)
        mesh_set.add_mesh(mesh)
        # UVs onto the face corners, then weld by position: seams become wedge discontinuities.
        mesh_set.compute_texcoord_transfer_vertex_to_wedge()
        mesh_set.meshing_remove_duplicate_vertices()
        mesh_set.meshing_decimation_quadric_edge_collapse_with_texture(
            targetfacenum=int(max_faces), preserveboundary=True, preservenormal=True)
        out = mesh_set.current_mesh()
        corners = out.face_matrix().astype(np.int64).reshape(-1)
        wedge_uv = out.wedge_tex_coord_matrix()
        # Split again: one vertex per distinct (position index, u, v).
        key = np.hstack([corners[:, None].astype(np.float64), wedge_uv])
        unique, inverse = np.unique(key, axis=0, return_inverse=True)
        new_vertices = out.vertex_matrix()[unique[:, 0].astype(np.int64)]
        return new_vertices, inverse.reshape(-1, 3).astype(np.int64), unique[:, 1:]
    mesh = pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32))
    if attribute is not None:
        # A custom float attribute, not pymeshlab's vertex colour, which is 8-bit and would
        # quantise linear colours; surviving vertices keep their own value.
        mesh.add_vertex_custom_point_attribute(attribute, "albedo")
    mesh_set.add_mesh(mesh)
    mesh_set.meshing_decimation_quadric_edge_collapse(targetfacenum=int(max_faces), preservenormal=True)
    out = mesh_set.current_mesh()
    colours = out.vertex_custom_point_attribute_matrix("albedo") if attribute is not None else None
    vertices, faces, colours, _ = _drop_unreferenced(
        out.vertex_matrix(), out.face_matrix().astype(np.int64), colours)
    return vertices, faces, colours
