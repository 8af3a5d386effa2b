"""Skinned and morphed glTF: the skin's joints place a skinned mesh (its node transform is
ignored, glTF 2.0 "Skins"), morph targets apply at their default weights. Every file here is
packed by hand (trimesh cannot write skins) and every expectation is computed from the vertex
data written, not by the code under test."""
import base64
import json
from pathlib import Path

import numpy as np
import pytest

from dataprep.inputs.canonical import canonicalise
from dataprep.inputs.scan import ScanError
from dataprep.inputs.scans import load_scan_path

ASSETS = Path(__file__).resolve().parents[4] / "shared" / "assets"

from conftest import S45, _body, _pack, _rigged, _write_glb  # noqa: E402  (the glTF builders test_verify_outputs shares)

def _write_gltf(path, document, blob):
    """A .gltf with its buffer in a .bin file beside it."""
    path.with_suffix(".bin").write_bytes(blob)
    document["buffers"][0]["uri"] = path.with_suffix(".bin").name
    path.write_text(json.dumps(document))
    return path


@pytest.mark.parametrize("write", [_write_glb, _write_gltf])
def test_rigged_export_loads_in_bind_pose_at_true_size(tmp_path, write):
    document, blob, vertices = _rigged()
    scan = load_scan_path(write(tmp_path / f"body.{'glb' if write is _write_glb else 'gltf'}", document, blob))
    # Joint world @ inverse bind matrix is the identity: the stored metres, whatever the armature.
    np.testing.assert_allclose(scan.vertices, vertices, atol=1e-6)
    canonical = canonicalise(scan)
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    np.testing.assert_allclose(canonical.vertices, vertices - (low + high) / 2, atol=1e-6)
    extent = canonical.vertices.max(axis=0) - canonical.vertices.min(axis=0)
    assert extent[1] == pytest.approx(1.7, abs=1e-6)
    assert canonical.vertices[vertices[:, 1] > 1.0, 1] == pytest.approx(0.85, abs=1e-6)   # head up


def test_unskinned_mesh_under_the_armature_keeps_its_node_transform(tmp_path):
    document, blob, vertices = _rigged(skin=False)
    scan = load_scan_path(_write_glb(tmp_path / "body.glb", document, blob))
    # Armature: 0.01 times a quarter turn about X, (x, y, z) -> 0.01 (x, -z, y): lying down.
    np.testing.assert_allclose(scan.vertices, 0.01 * vertices[:, [0, 2, 1]] * [1, -1, 1], atol=1e-9)
    extent = scan.vertices.max(axis=0) - scan.vertices.min(axis=0)
    np.testing.assert_allclose(extent, [0.003, 0.003, 0.017], atol=1e-6)
    with pytest.raises(ScanError, match="absurd scale"):
        canonicalise(scan)


@pytest.mark.parametrize("weights_u8", [False, True])
def test_joint_away_from_bind_pose_moves_what_it_weights(tmp_path, weights_u8):
    """The head joint turned a quarter about Z: about its position (0, 1.4, 0), (x, y) ->
    (-(y - 1.4), x + 1.4). The top ring follows it, the bottom ring stays, the top centre
    (weights w_hips, w_head) lands at the weighted mean of the two."""
    document, blob, vertices = _rigged(head_rotation=(0.0, 0.0, S45, S45), weights_u8=weights_u8)
    scan = load_scan_path(_write_glb(tmp_path / "posed.glb", document, blob))
    x, y, z = vertices.T
    turned = np.stack([-(y - 1.4), x + 1.4, z], axis=1)
    head = y > 1.0
    expected = np.where(head[:, None], turned, vertices)
    w_head = 128 / 255 if weights_u8 else 0.5
    expected[3] = (1 - w_head) * vertices[3] + w_head * turned[3]
    np.testing.assert_allclose(scan.vertices, expected, atol=1e-6)


def _morphed_gltf(path, node_weights=None):
    """An unskinned body at the scene root, in a .gltf with a data: URI buffer, with one morph
    target moving the top ring 0.2 m along +Z and default mesh weight 0.5."""
    vertices, faces = _body()
    offsets = np.zeros_like(vertices)
    offsets[vertices[:, 1] > 1.0, 2] = 0.2
    blob, views, accessors = _pack([(vertices, 3, False), (faces, 1, False), (offsets, 3, False)])
    node = {"mesh": 0, "translation": [1.0, 0, 0], **({"weights": node_weights} if node_weights else {})}
    document = {
        "asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [node],
        "meshes": [{"weights": [0.5], "primitives": [{"attributes": {"POSITION": 0}, "indices": 1,
                                                      "targets": [{"POSITION": 2}], "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.6, 0.5, 1.0]}}],
        "buffers": [{"byteLength": len(blob),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
        "bufferViews": views, "accessors": accessors,
    }
    path.write_text(json.dumps(document))
    return path, vertices.astype(np.float64), offsets.astype(np.float64)


@pytest.mark.parametrize("node_weights, weight", [(None, 0.5), ([0.25], 0.25)])
def test_morph_target_applies_at_its_default_weight(tmp_path, node_weights, weight):
    path, vertices, offsets = _morphed_gltf(tmp_path / "morph.gltf", node_weights)
    scan = load_scan_path(path)
    # node.weights, when given, override mesh.weights; the node's translation still applies.
    np.testing.assert_allclose(scan.vertices, vertices + weight * offsets + [1.0, 0, 0], atol=1e-6)


def test_malformed_skins_are_scan_errors(tmp_path):
    document, blob, _ = _rigged(joint_of_head=7)            # the skin has 2 joints
    with pytest.raises(ScanError, match=r"bad\.glb.*joint index 7.*2 joints"):
        load_scan_path(_write_glb(tmp_path / "bad.glb", document, blob))
    document, blob, _ = _rigged()
    document["accessors"][4]["count"] = 3                   # 3 matrices in a 2-matrix bufferView
    with pytest.raises(ScanError, match=r"short\.glb.*accessor 4.*bufferView 4"):
        load_scan_path(_write_glb(tmp_path / "short.glb", document, blob))
    document, blob, _ = _rigged()
    document["accessors"][0]["sparse"] = {"count": 1}
    with pytest.raises(ScanError, match=r"sparse\.glb.*accessor 0 is sparse"):
        load_scan_path(_write_glb(tmp_path / "sparse.glb", document, blob))


@pytest.mark.skipif(not ASSETS.is_dir(), reason="shared assets absent")
def test_cesium_man_loads_as_before():
    """CesiumMan's inverse bind matrices undo its joints' rest pose *and* the Z_UP and
    Armature nodes above them, so skinning gives what its node transform gave before skins
    were applied (counts and bounds recorded with the loader of that time)."""
    scan = load_scan_path(ASSETS / "scans" / "CesiumMan" / "CesiumMan.glb")
    assert len(scan.vertices) == 3273 and len(scan.faces) == 4672
    np.testing.assert_allclose(scan.vertices.min(axis=0), [-0.5691371, 0.0, -0.13100002], atol=1e-5)
    np.testing.assert_allclose(scan.vertices.max(axis=0), [0.56913691, 1.50654995, 0.18095402], atol=1e-5)
