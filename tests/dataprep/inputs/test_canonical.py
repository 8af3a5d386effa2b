"""The canonical frame, against points worked out by hand."""
from pathlib import Path

import numpy as np
import pytest
import trimesh

from dataprep.inputs.canonical import canonicalise
from dataprep.inputs.scan import Scan, ScanError

ASSETS = Path(__file__).resolve().parents[4] / "shared" / "assets"


def box_scan(low, high, name="box.obj"):
    box = trimesh.creation.box(bounds=[low, high])
    return Scan("box", Path(name), box.vertices.copy(), box.faces.copy(),
                vertex_colors=np.ones((8, 3), np.float32))


def apply(transform, point):
    return (transform @ np.append(point, 1.0))[:3]


def signed_volume(vertices, faces):
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6


def test_z_up_centimetre_box_facing_minus_y():
    # A person-sized box in a Z-up, centimetre file (Blender style: the front faces -Y):
    # x in [0, 50] (side to side), y in [-10, 20] (front at y = -10), z in [100, 280] (180 cm).
    scan = box_scan((0, -10, 100), (50, 20, 280))
    out = canonicalise(scan, up="+z", facing="-y")
    # By hand: centre (25, 5, 190); X = (x - 25)/100, Y = (z - 190)/100, Z = -(y - 5)/100.
    expected = {
        (0, -10, 100): (-0.25, -0.90, 0.15),
        (50, 20, 280): (0.25, 0.90, -0.15),
        (50, -10, 100): (0.25, -0.90, 0.15),
        (0, 20, 280): (-0.25, 0.90, -0.15),
    }
    for source, canonical in expected.items():
        np.testing.assert_allclose(apply(out.transform, source), canonical, atol=1e-12)
    extent = out.vertices.max(axis=0) - out.vertices.min(axis=0)
    np.testing.assert_allclose(extent, [0.5, 1.8, 0.3], atol=1e-12)
    np.testing.assert_allclose(out.vertices.min(axis=0) + out.vertices.max(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(out.vertices, [apply(out.transform, v) for v in scan.vertices], atol=1e-12)
    assert "cm" in out.notes[-1]
    # Rotation and positive scale keep the winding: outward faces stay outward.
    assert signed_volume(scan.vertices, scan.faces) > 0 and signed_volume(out.vertices, out.faces) > 0


def test_facing_rotation_moves_the_marked_front_vertex_to_plus_z():
    # Y-up metres, but the person faces +X: a "nose" vertex sticks out at +X.
    vertices = np.array([[0, 0, 0], [0, 1.7, 0], [0, 0.85, 0.2], [0, 0.85, -0.2], [0.3, 1.6, 0]])
    faces = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 4]])
    scan = Scan("p", Path("p.ply"), vertices, faces, vertex_colors=np.ones((5, 3), np.float32))
    out = canonicalise(scan, up="+y", facing="+x")
    nose = out.vertices[4]
    assert nose[2] == pytest.approx(out.vertices[:, 2].max()) and nose[2] > 0
    # facing +X with +Y up: the person's left (up x facing) is -Z in the file, +X canonically.
    left = out.vertices[3]                      # the file's (0, 0.85, -0.2)
    assert left[0] == pytest.approx(out.vertices[:, 0].max()) and left[0] > 0


def test_auto_units_and_absurd_scale():
    assert "mm" in canonicalise(box_scan((0, 0, 0), (300, 1750, 200))).notes[-1]
    assert "unit m" in canonicalise(box_scan((0, 0, 0), (0.3, 1.75, 0.2))).notes[-1]
    for height in (0.1, 10.0, 5000.0):                       # below, between and above the ranges
        with pytest.raises(ScanError, match=r"box\.obj.*absurd scale.*" + f"{height:g}"):
            canonicalise(box_scan((0, 0, 0), (0.1, height, 0.1)))


def test_explicit_units_are_checked():
    inches = canonicalise(box_scan((0, 0, 0), (10, 70, 10)), unit="in")
    extent = inches.vertices.max(axis=0) - inches.vertices.min(axis=0)
    assert extent[1] == pytest.approx(70 * 0.0254)
    with pytest.raises(ScanError, match="absurd scale"):
        canonicalise(box_scan((0, 0, 0), (40, 180, 30)), unit="m")      # a 180 m person


def test_target_height_and_composition():
    scan = box_scan((0, 0, 0), (40, 180, 30))
    first = canonicalise(scan, target_height=1.7)
    extent = first.vertices.max(axis=0) - first.vertices.min(axis=0)
    np.testing.assert_allclose(extent, np.array([40, 180, 30]) * 1.7 / 180, atol=1e-12)
    # A second pass (Z up now, say) composes onto the first: the transform still maps the
    # source file to the stored vertices.
    second = canonicalise(first, up="+z", facing="+y", unit="m")
    mapped = [apply(second.transform, v) for v in scan.vertices]
    np.testing.assert_allclose(second.vertices, mapped, atol=1e-12)
    assert len(second.notes) == 2 and scan.notes == []


def test_up_and_facing_must_be_perpendicular():
    with pytest.raises(ScanError, match="box.obj.*perpendicular"):
        canonicalise(box_scan((0, 0, 0), (0.4, 1.8, 0.3)), up="+y", facing="-y")


@pytest.mark.skipif(not ASSETS.is_dir(), reason="shared assets absent")
def test_cesium_man_canonical_height():
    from dataprep.inputs.scans import load_scan_path
    out = canonicalise(load_scan_path(ASSETS / "scans" / "CesiumMan" / "CesiumMan.glb"))
    extent = out.vertices.max(axis=0) - out.vertices.min(axis=0)
    assert extent[1] == pytest.approx(1.5, rel=0.03)
    np.testing.assert_allclose(out.vertices.min(axis=0) + out.vertices.max(axis=0), 0, atol=1e-9)


def test_height_m_sizes_a_unitless_scan(tmp_path):
    # A head scan 8 file units tall fits no unit (issue 14): refused under auto, sized by height_m.
    head = box_scan((-2, 0, -3), (2, 8, 3))
    with pytest.raises(ScanError, match="absurd scale"):
        canonicalise(head)
    out = canonicalise(head, height_m=0.25)
    extent = out.vertices.max(axis=0) - out.vertices.min(axis=0)
    np.testing.assert_allclose(extent, np.array([4, 8, 6]) * 0.25 / 8, atol=1e-12)
    np.testing.assert_allclose(out.transform[:3, :3], np.eye(3) * 0.25 / 8, atol=1e-15)  # recorded
    np.testing.assert_allclose([apply(out.transform, v) for v in head.vertices], out.vertices, atol=1e-12)
    assert "height_m 0.25 (sidecar)" in out.notes[-1]
    # A job-wide target height still wins: it rescales every scan to exactly that height.
    tall = canonicalise(head, height_m=0.25, target_height=1.0).vertices
    assert tall[:, 1].max() - tall[:, 1].min() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="not both"):
        canonicalise(head, unit="cm", height_m=0.25)


def test_height_m_through_the_sidecar(tmp_path):
    from dataprep.inputs.scans import load_scan, source_for_path

    folder = tmp_path / "head"
    folder.mkdir()
    box = trimesh.creation.box(bounds=[(-2, 0, -3), (2, 8, 3)])
    box.visual.vertex_colors = np.tile([200, 150, 120, 255], (8, 1))
    box.export(folder / "head.ply")
    (folder / "scan.toml").write_text("height_m = 0.24\n")
    source = source_for_path(folder)
    assert source.frame["height_m"] == 0.24
    out = canonicalise(load_scan(source), **source.frame)
    assert out.vertices[:, 1].max() - out.vertices[:, 1].min() == pytest.approx(0.24)
    for text, reason in (('height_m = "tall"', "key 'height_m'"), ("height_m = 9.0", r"\[0.05, 5"),
                         ("height_m = true", "key 'height_m'"),
                         ('height_m = 0.24\nunit = "cm"', "'unit' and 'height_m'")):
        (folder / "scan.toml").write_text(text + "\n")
        with pytest.raises(ScanError, match=reason):
            load_scan(source_for_path(folder))
