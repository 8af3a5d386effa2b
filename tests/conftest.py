"""Shared helpers for tests: analytic test objects as Scans, the shared assets folder, and shards
of the synthetic person rendered by a small job."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh

from dataprep.inputs.scan import Scan

ASSETS = Path(__file__).resolve().parents[2] / "shared" / "assets"


def synth_person_shards(root: Path, job: dict) -> Path:
    """Render the synthetic person (dataprep.synth.procedural) with a job spec dict into root/shards."""
    from dataprep.jobs.execute import run_job
    from dataprep.jobs.spec import parse_job
    from dataprep.synth.procedural import write_synth_inputs

    scans, hdris = write_synth_inputs(root / "inputs")
    assert run_job(parse_job(job), scans, hdris, root / "shards", workers=0, progress=False).ok
    return root / "shards"


@pytest.fixture
def assets() -> Path:
    if not ASSETS.is_dir():
        pytest.skip(f"shared assets not found at {ASSETS}")
    return ASSETS


def coloured_scan(mesh: trimesh.Trimesh, colours, scan_id: str = "test") -> Scan:
    """A Scan with per-vertex linear albedo: one colour for all, or an (V, 3) array."""
    colours = np.broadcast_to(np.asarray(colours, np.float32), (len(mesh.vertices), 3)).copy()
    return Scan(scan_id, Path(f"{scan_id}.ply"), np.asarray(mesh.vertices, np.float64),
                np.asarray(mesh.faces, np.int64), vertex_colors=colours)


def sphere(radius: float, centre=(0.0, 0.0, 0.0), subdivisions: int = 5) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(centre)
    return mesh


def flat_box(extents, transform=None) -> trimesh.Trimesh:
    """A box whose faces do not share vertices, so each face keeps its own flat normal."""
    mesh = trimesh.creation.box(extents=extents, transform=transform)
    mesh.unmerge_vertices()
    return mesh


def ray_sphere(origins, directions, centre, radius):
    """Closed-form near and far ray parameters (NaN where the line misses) and the discriminant."""
    oc = origins - np.asarray(centre)
    b = (directions * oc).sum(axis=1)
    disc = b * b - ((oc * oc).sum(axis=1) - radius * radius)
    root = np.sqrt(np.where(disc >= 0, disc, np.nan))
    return -b - root, -b + root, disc


# ---- hand-packed glTF files (tests/dataprep/inputs/test_gltf_skin.py, checks/test_verify_outputs.py)

S45 = float(np.sqrt(0.5))                           # sin 45 = cos 45: quaternions of quarter turns
COMPONENT = {np.dtype(np.float32): 5126, np.dtype(np.uint8): 5121, np.dtype(np.uint16): 5123}
TYPE = {1: "SCALAR", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


def _body():
    """A cylinder 1.7 m tall along +Y, feet at y = 0 (float32, as written to the file)."""
    cylinder = trimesh.creation.cylinder(radius=0.15, height=1.7, sections=8)
    vertices = cylinder.vertices[:, [0, 2, 1]] * [1, 1, -1] + [0, 0.85, 0]   # (x, z, -y): z -> y
    return vertices.astype(np.float32), cylinder.faces.astype(np.uint16)


def _pack(arrays):
    """(binary blob, bufferViews, accessors) for a list of (array, glTF type width, normalized)."""
    blob, views, accessors = b"", [], []
    for array, width, normalized in arrays:
        data = np.ascontiguousarray(array).tobytes()
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        accessor = {"bufferView": len(views) - 1, "componentType": COMPONENT[array.dtype],
                    "count": array.size // width, "type": TYPE[width]}
        if normalized:
            accessor["normalized"] = True
        accessors.append(accessor)
        blob += data + b"\0" * (-len(data) % 4)
    return blob, views, accessors


def _rigged(skin=True, head_rotation=(0.0, 0.0, 0.0, 1.0), weights_u8=False, joint_of_head=1):
    """The common export: an armature node turned 90 degrees about X and scaled 0.01 holds a
    hips joint (its own -90 degrees and x100 undo that, so the hips sit at (0, 0.9, 0) in the
    world, unrotated), a head joint 0.5 m above the hips, and the body mesh, whose stored
    vertices are metres, +Y up. Inverse bind matrices: inverses of the joints' world
    matrices, written by hand. Bottom ring: hips only; top ring: head only; top centre
    (vertex 3): half each."""
    vertices, faces = _body()
    head = vertices[:, 1] > 1.0
    joints = np.zeros((len(vertices), 4), np.uint8)
    joints[head, 0] = joint_of_head
    joints[3, :2] = (0, 1)
    weights = np.zeros((len(vertices), 4), np.float32)
    weights[:, 0] = 1.0
    weights[3, :2] = 0.5
    if weights_u8:      # normalized bytes: 0.5 is not representable, 127/255 + 128/255 is 1
        weights = np.round(weights * 255).astype(np.uint8)
        weights[3, :2] = (127, 128)
    ibm = np.stack([np.eye(4), np.eye(4)]).astype(np.float32)
    ibm[0, :3, 3], ibm[1, :3, 3] = (0, -0.9, 0), (0, -1.4, 0)
    ibm = ibm.transpose(0, 2, 1)                    # glTF matrices are column-major
    blob, views, accessors = _pack([(vertices, 3, False), (faces, 1, False), (joints, 4, False),
                                    (weights, 4, weights_u8), (ibm, 16, False)])
    body = {"name": "Body", "mesh": 0, **({"skin": 0} if skin else {})}
    document = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [
            {"name": "Armature", "rotation": [S45, 0, 0, S45], "scale": [0.01] * 3, "children": [1, 3]},
            {"name": "Hips", "translation": [0, 0, -90], "rotation": [-S45, 0, 0, S45],
             "scale": [100] * 3, "children": [2]},
            {"name": "Head", "translation": [0, 0.5, 0], "rotation": list(head_rotation)},
            body],
        "skins": [{"joints": [1, 2], "inverseBindMatrices": 4}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "JOINTS_0": 2, "WEIGHTS_0": 3},
                                    "indices": 1, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.6, 0.5, 1.0]}}],
        "buffers": [{"byteLength": len(blob)}], "bufferViews": views, "accessors": accessors,
    }
    return document, blob, vertices.astype(np.float64)


def _write_glb(path, document, blob):
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks)
    return path
