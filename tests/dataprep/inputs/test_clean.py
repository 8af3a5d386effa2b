"""Cleaning and decimation, checked against meshes whose defects are counted by hand."""
from pathlib import Path

import numpy as np
import pytest
import trimesh

from dataprep.inputs.clean import clean_scan
from dataprep.inputs.scan import Scan, ScanError

ASSETS = Path(__file__).resolve().parents[4] / "shared" / "assets"

# Two unit quads side by side; the UV seam runs along x = 1 (u = 0.5 on the left, 0.6 on the right).
POSITIONS_UV = [
    ((0, 0, 0), (0.0, 0.0)),    # 0
    ((1, 0, 0), (0.5, 0.0)),    # 1
    ((1, 1, 0), (0.5, 1.0)),    # 2
    ((0, 1, 0), (0.0, 1.0)),    # 3
    ((1, 0, 0), (0.6, 0.0)),    # 4  seam twin of 1: same position, other UV -> kept
    ((2, 0, 0), (1.0, 0.0)),    # 5
    ((2, 1, 0), (1.0, 1.0)),    # 6
    ((1, 1, 0), (0.6, 1.0)),    # 7  seam twin of 2 -> kept
    ((0, 0, 0), (0.0, 0.0)),    # 8  exact duplicate of 0 -> merged
    ((5, 5, 5), (0.0, 0.0)),    # 9  used by no face -> unreferenced
    ((0.5, 0, 0), (0.25, 0.0)),  # 10 only in the zero-area face -> unreferenced after it goes
]
FACES = [
    (0, 1, 2), (0, 2, 3),       # left quad
    (4, 5, 6), (4, 6, 7),       # right quad
    (8, 2, 3),                  # is (0, 2, 3) once 8 merges into 0: duplicate
    (2, 3, 0),                  # (0, 2, 3) rotated: duplicate
    (0, 3, 2),                  # (0, 2, 3) reversed: the other side of the sheet, kept
    (1, 1, 2),                  # repeated index: degenerate
    (0, 1, 10),                 # collinear corners: zero area, degenerate
]
KEPT = [(0, 1, 2), (0, 2, 3), (4, 5, 6), (4, 6, 7), (0, 3, 2)]


def seam_scan():
    vertices = np.array([p for p, _ in POSITIONS_UV], dtype=np.float64)
    uv = np.array([t for _, t in POSITIONS_UV], dtype=np.float64)
    return Scan("seams", Path("seams.obj"), vertices, np.array(FACES, dtype=np.int64), uv=uv,
                texture=np.zeros((2, 2, 3), np.float32))


def corners(vertices, attribute, faces):
    """Faces as tuples of (position, attribute) corners, rotated to a canonical start."""
    out = set()
    for face in faces:
        tup = [tuple(vertices[i]) + tuple(attribute[i]) for i in face]
        k = tup.index(min(tup))
        out.add(tuple(tup[k:] + tup[:k]))
    return out


def test_clean_counts_and_keeps_uv_seams():
    scan = seam_scan()
    cleaned = clean_scan(scan)
    assert "merged 1 duplicate vertices, removed 2 degenerate faces, 2 duplicate faces, " \
           "2 unreferenced vertices" in cleaned.notes[-2]
    assert cleaned.notes[-1] == "warning: cleaning removed 4 of 9 faces (44.4%: 2 degenerate, 2 duplicate)"
    assert len(cleaned.faces) == 5 and len(cleaned.vertices) == 8
    assert corners(cleaned.vertices, cleaned.uv, cleaned.faces) == corners(scan.vertices, scan.uv, KEPT)
    at_seam = cleaned.uv[np.all(cleaned.vertices == (1, 0, 0), axis=1)]
    assert sorted(at_seam[:, 0]) == [0.5, 0.6]
    assert len(scan.vertices) == 11 and cleaned.texture is scan.texture      # input untouched


def test_clean_keeps_vertices_that_differ_only_in_colour():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    colours = np.array([[1, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0], [1, 0, 0]], np.float32)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    cleaned = clean_scan(Scan("c", Path("c.ply"), vertices, faces, vertex_colors=colours))
    assert len(cleaned.vertices) == 5                  # only vertex 5 (= vertex 2) merges
    assert cleaned.vertex_colors.dtype == np.float32 and cleaned.uv is None


def test_all_degenerate_is_a_scan_error():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    scan = Scan("flat", Path("flat.obj"), vertices, np.array([[0, 1, 2]]),
                vertex_colors=np.ones((3, 3), np.float32))
    with pytest.raises(ScanError, match="flat.obj"):
        clean_scan(scan)


def seam_grid(n=40):
    """A unit square in two halves split at x = 0.5, mapped u = 0.4 x (left), 0.5 + 0.4 x (right)."""
    vertices, uv, faces = [], [], []
    half = n // 2
    for offset, columns in ((0.0, range(0, half + 1)), (0.5, range(half, n + 1))):
        start, cols = len(vertices), list(columns)
        for j in range(n + 1):
            for c in cols:
                x, y = c / n, j / n
                vertices.append((x, y, 0.0))
                uv.append((offset + 0.4 * x, y))
        w = len(cols)
        for j in range(n):
            for i in range(w - 1):
                a = start + j * w + i
                faces += [(a, a + 1, a + w + 1), (a, a + w + 1, a + w)]
    return Scan("grid", Path("grid.obj"), np.array(vertices), np.array(faces), uv=np.array(uv),
                texture=np.zeros((2, 2, 3), np.float32))


def test_decimation_reaches_budget_and_keeps_uvs_and_seam():
    scan = seam_grid()
    assert len(scan.faces) == 3200
    out = clean_scan(scan, max_faces=400)
    assert len(out.faces) <= 400 and "decimated 3200 ->" in out.notes[-1]
    assert out.uv.shape == (len(out.vertices), 2)
    assert out.uv.min() >= 0 and out.uv.max() <= 1
    x = out.vertices[:, 0]
    # UVs still follow the map; on a flat grid every collapse costs nothing, so a few vertices
    # near the seam take the other side's UV: bound those loosely, most must be exact.
    error = np.minimum(np.abs(out.uv[:, 0] - 0.4 * x), np.abs(out.uv[:, 0] - (0.5 + 0.4 * x)))
    assert np.median(error) < 1e-6 and error.max() < 0.05
    on_seam = np.isclose(x, 0.5)
    assert np.isclose(out.uv[on_seam, 0], 0.2).any() and np.isclose(out.uv[on_seam, 0], 0.7).any()
    # No cracks at the seam: welded by position, the only open edges are the square's outline.
    positions, weld = np.unique(out.vertices, axis=0, return_inverse=True)
    welded = trimesh.Trimesh(positions, weld.reshape(-1)[out.faces], process=False)
    assert welded.euler_number == 1 and (welded.face_normals[:, 2] > 0).all()   # a disk, no folds
    once = trimesh.grouping.group_rows(welded.edges_sorted, require_count=1)
    open_edges = welded.vertices[welded.edges[once]]
    on_outline = np.isclose(open_edges[..., :2], 0) | np.isclose(open_edges[..., :2], 1)   # (E, 2, 2)
    assert len(open_edges) and on_outline.all(axis=1).any(axis=-1).all()   # both ends on one side
    np.testing.assert_allclose(out.vertices.min(axis=0), [0, 0, 0], atol=1e-9)   # boundary kept
    np.testing.assert_allclose(out.vertices.max(axis=0), [1, 1, 0], atol=1e-9)


def test_decimation_is_deterministic():
    a, b = clean_scan(seam_grid(), max_faces=500), clean_scan(seam_grid(), max_faces=500)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.uv, b.uv)


def test_decimation_keeps_exact_linear_vertex_colours():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    colours = ((sphere.vertices + 1) / 2).astype(np.float32)
    scan = Scan("ball", Path("ball.ply"), sphere.vertices.copy(), sphere.faces.copy(), vertex_colors=colours)
    out = clean_scan(scan, max_faces=200)
    assert len(out.faces) <= 200 and out.vertex_colors.shape == (len(out.vertices), 3)
    known = {tuple(c) for c in colours}
    assert all(tuple(c) in known for c in out.vertex_colors)        # no 8-bit rounding, no blending


@pytest.mark.skipif(not ASSETS.is_dir(), reason="shared assets absent")
def test_decimate_real_spot():
    from dataprep.inputs.scans import load_scan_path
    scan = load_scan_path(ASSETS / "scans" / "spot")
    out = clean_scan(scan, max_faces=2000)
    assert len(out.faces) <= 2000
    # pymeshlab keeps texture coordinates as float32
    assert (out.uv.min(axis=0) >= scan.uv.min(axis=0) - 1e-6).all()
    assert (out.uv.max(axis=0) <= scan.uv.max(axis=0) + 1e-6).all()
    assert out.texture is scan.texture


def test_cleaning_warns_only_when_it_removes_more_than_one_percent():
    sphere = trimesh.creation.icosphere(subdivisions=3)          # 1280 faces
    faces = np.asarray(sphere.faces)

    def cleaned_notes(extra: int) -> list[str]:
        doubled = np.concatenate([faces, faces[:extra]])          # `extra` duplicate faces
        scan = Scan("s", Path("s.ply"), np.asarray(sphere.vertices), doubled,
                    vertex_colors=np.ones((len(sphere.vertices), 3), np.float32))
        return [n for n in clean_scan(scan).notes if n.startswith("warning:")]

    assert cleaned_notes(12) == []                                # 12 of 1292: 0.93%
    assert cleaned_notes(14) == ["warning: cleaning removed 14 of 1294 faces (1.1%: 0 degenerate, 14 duplicate)"]
