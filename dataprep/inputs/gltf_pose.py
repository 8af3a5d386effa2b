"""Skinned and morphed glTF meshes, posed as glTF 2.0 says, before trimesh reads the file.

trimesh (4 and 5) ignores skins and morph targets: it places every mesh by its node's world
transform. glTF 2.0 ("Skins") says the transform of a node holding a skinned mesh is ignored
and the skin's joints place it: a vertex at stored position p lands at

    sum_i w_i * (world(joint_i) @ inverseBindMatrix_i) @ p

Exporters put the armature's unit scale and axis turn on a node above the mesh (Blender: 0.01
and a quarter turn about X) and bake their inverse into the inverse bind matrices, so a rig
in metres loaded by node transforms came in 0.01 times too small and lying down. Morph targets
apply first, at their default weights (node.weights, else mesh.weights):
p += sum_k weight_k * target_k.POSITION.

How: `posed_gltf` returns the file rewritten so that trimesh reads the posed positions. Each
posed mesh node gets a copy of its mesh whose POSITION accessors hold the posed positions (in
one new buffer, a base64 data: URI, which trimesh reads in GLB files too); a skinned one moves
to a new root node without a transform (its world coordinates are final) and the old node
keeps its children. Everything else (materials, UVs, vertex order, which node has which
primitive) stays as trimesh would read it, so nothing has to be matched up afterwards.
Normals are not posed (the toolkit computes its own from the faces).

The accessor reader is written by hand (a few lines of numpy) rather than adding pygltflib,
which would read the JSON but not skin anything. Sparse accessors and Draco-compressed posed
primitives are refused.
"""
from __future__ import annotations

import base64
import json
import struct
from copy import deepcopy
from pathlib import Path
from urllib.parse import unquote

import numpy as np
from trimesh.transformations import quaternion_matrix

from dataprep.inputs.mesh_files import GLB_JSON, check_accessors, glb_document
from dataprep.inputs.scan import ScanError

DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
GLB_MAGIC = 0x46546C67


def posed_gltf(path: Path) -> bytes | None:
    """The glTF/GLB at `path` with its skinned and morphed meshes posed (see the module
    docstring), as bytes of the same format; None when no mesh needs it (or the file is not
    readable JSON: trimesh then says what is wrong with it)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ScanError(path, f"cannot read: {err.strerror or err}") from None
    glb = data[:4] == b"glTF"
    try:
        document = glb_document(data) if glb else json.loads(data)
    except (ValueError, struct.error):
        return None
    if not isinstance(document, dict):
        return None
    # Every count the reader below allocates from is backed by bytes (load_scan has checked this
    # already; posed_gltf may be called on its own).
    check_accessors(path, document)
    nodes = document.get("nodes", [])
    todo = [i for i, node in enumerate(nodes)
            if "mesh" in node and ("skin" in node or any(_morph_weights(path, document, i)))]
    if not todo:      # checked first: files that need no posing load exactly as trimesh reads them
        return None
    scene = _scene(document)
    shown = _reachable(path, nodes, scene.get("nodes", []))
    todo = [i for i in todo if i in shown]
    if not todo:
        return None
    worlds, reader = _world_matrices(path, nodes), _Accessors(path, document, data if glb else None)
    posed = bytearray()
    for i in todo:
        _pose_node(path, document, scene, i, worlds, reader, posed)
    document.setdefault("buffers", []).append(
        {"byteLength": len(posed), "uri": "data:application/octet-stream;base64," + base64.b64encode(posed).decode()})
    return _glb_with(data, document) if glb else json.dumps(document).encode()


def _pose_node(path: Path, document: dict, scene: dict, i: int, worlds: list, reader: "_Accessors",
               posed: bytearray) -> None:
    """Give node `i` a copy of its mesh with posed positions (appended to `posed`); a skinned
    node's mesh moves to a new root node without a transform (its positions are world ones)."""
    nodes, node = document["nodes"], document["nodes"][i]
    mesh = deepcopy(_item(path, document, "meshes", node["mesh"]))
    weights = _morph_weights(path, document, i)
    for primitive in mesh.get("primitives", []):
        if "KHR_draco_mesh_compression" in primitive.get("extensions", {}):
            raise ScanError(path, f"node {i}: skinned or morphed Draco-compressed meshes are not supported")
        positions = _morphed(path, reader, primitive, weights)
        if "skin" in node:
            skin = _item(path, document, "skins", node["skin"])
            positions = _skinned(path, reader, primitive, positions, skin, worlds, worlds[i])
        primitive["attributes"]["POSITION"] = _append_positions(document, posed, positions)
        primitive.pop("targets", None)
    mesh.pop("weights", None)
    document["meshes"].append(mesh)
    if "skin" in node:
        nodes.append({"name": node.get("name", f"node {i}"), "mesh": len(document["meshes"]) - 1})
        scene["nodes"].append(len(nodes) - 1)
        for key in ("mesh", "skin", "weights"):     # the old node keeps its transform and children
            node.pop(key, None)
    else:
        node["mesh"] = len(document["meshes"]) - 1
        node.pop("weights", None)


def _item(path: Path, document: dict, kind: str, index) -> dict:
    items = document.get(kind, [])
    if not isinstance(index, int) or not 0 <= index < len(items):
        raise ScanError(path, f"{kind} index {index!r} out of range (the file has {len(items)})")
    return items[index]


def _scene(document: dict) -> dict:
    """The scene trimesh shows: `scene`, else the first (a file without scenes has none)."""
    scenes = document.get("scenes") or [{"nodes": []}]
    index = document.get("scene", 0)
    return scenes[index] if isinstance(index, int) and 0 <= index < len(scenes) else {"nodes": []}


def _reachable(path: Path, nodes: list, roots: list) -> set[int]:
    found, stack = set(), list(roots)
    while stack:
        i = stack.pop()
        if not isinstance(i, int) or not 0 <= i < len(nodes) or i in found:
            raise ScanError(path, f"node {i!r} is out of range or reached twice (the nodes do not form trees)")
        found.add(i)
        stack.extend(nodes[i].get("children", []))
    return found


def _local_matrix(node: dict) -> np.ndarray:
    """A node's matrix (column-major in the file) or T @ R @ S (rotation an x, y, z, w quaternion)."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    matrix = quaternion_matrix([w, x, y, z])
    matrix[:3, :3] *= np.asarray(node.get("scale", (1.0, 1.0, 1.0)), dtype=np.float64)
    matrix[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return matrix


def _world_matrices(path: Path, nodes: list) -> list[np.ndarray]:
    """World matrix of every node, scene or not (a skin's joints need not be in the scene)."""
    children = [c for node in nodes for c in node.get("children", [])]
    if not all(isinstance(c, int) and 0 <= c < len(nodes) for c in children) or len(set(children)) < len(children):
        raise ScanError(path, "node children are out of range or shared (the nodes do not form trees)")
    worlds = [None] * len(nodes)
    stack = [(i, np.eye(4)) for i in sorted(set(range(len(nodes))) - set(children))]
    while stack:
        i, above = stack.pop()
        worlds[i] = above @ _local_matrix(nodes[i])
        stack.extend((child, worlds[i]) for child in nodes[i].get("children", []))
    if any(world is None for world in worlds):
        raise ScanError(path, "the node hierarchy has a cycle")
    return worlds


def _morph_weights(path: Path, document: dict, i: int) -> list[float]:
    node = document["nodes"][i]
    mesh = _item(path, document, "meshes", node["mesh"])
    return [float(w) for w in node.get("weights", mesh.get("weights", []))]


def _morphed(path: Path, reader: "_Accessors", primitive: dict, weights: list[float]) -> np.ndarray:
    if "POSITION" not in primitive.get("attributes", {}):
        raise ScanError(path, "a mesh primitive has no POSITION")
    positions = reader(primitive["attributes"]["POSITION"], width=3).astype(np.float64)
    for weight, target in zip(weights, primitive.get("targets", [])):
        if weight and "POSITION" in target:
            offsets = reader(target["POSITION"], width=3)
            if len(offsets) != len(positions):
                raise ScanError(path, f"morph target accessor {target['POSITION']} has {len(offsets)} "
                                      f"positions, the primitive {len(positions)}")
            positions += weight * offsets
    return positions


def _skinned(path: Path, reader: "_Accessors", primitive: dict, positions: np.ndarray, skin: dict,
             worlds: list, node_world: np.ndarray) -> np.ndarray:
    """Linear blend skinning of `positions` (glTF 2.0, "Skins"), with every JOINTS_n/WEIGHTS_n set."""
    joints = skin.get("joints", [])
    if not joints or not all(isinstance(j, int) and 0 <= j < len(worlds) for j in joints):
        raise ScanError(path, f"skin joints {joints!r} are not node indices of the file")
    if "inverseBindMatrices" in skin:
        inverse_bind = reader(skin["inverseBindMatrices"], width=16).reshape(-1, 4, 4).transpose(0, 2, 1)
        if len(inverse_bind) < len(joints):
            raise ScanError(path, f"skin has {len(joints)} joints but {len(inverse_bind)} inverse bind matrices")
    else:
        inverse_bind = np.broadcast_to(np.eye(4), (len(joints), 4, 4))
    matrices = (np.stack([worlds[j] for j in joints]) @ inverse_bind[:len(joints)])[:, :3]   # (J, 3, 4)
    homogeneous = np.c_[positions, np.ones(len(positions))]
    attributes = primitive["attributes"]
    moved, total, n = np.zeros_like(positions), np.zeros(len(positions)), 0
    while f"JOINTS_{n}" in attributes and f"WEIGHTS_{n}" in attributes:
        index = reader(attributes[f"JOINTS_{n}"], width=4, integer=True)
        weight = reader(attributes[f"WEIGHTS_{n}"], width=4).astype(np.float64)
        if len(index) != len(positions) or len(weight) != len(positions):
            raise ScanError(path, f"JOINTS_{n}/WEIGHTS_{n} do not have one entry per vertex")
        if index.max(initial=0) >= len(joints):
            raise ScanError(path, f"JOINTS_{n} holds joint index {index.max()}, the skin has {len(joints)} joints")
        for k in range(4):
            moved += weight[:, k, None] * np.einsum("vij,vj->vi", matrices[index[:, k]], homogeneous)
        total += weight.sum(axis=1)
        n += 1
    if n == 0:
        raise ScanError(path, "a skinned mesh primitive has no JOINTS_0 and WEIGHTS_0")
    # Weights should sum to 1; quantised ones only nearly do, so normalise. A vertex without
    # any weight stays where the mesh node would put it.
    unweighted = total <= 0
    moved[~unweighted] /= total[~unweighted, None]
    moved[unweighted] = homogeneous[unweighted] @ node_world[:3].T
    return moved


def _append_positions(document: dict, posed: bytearray, positions: np.ndarray) -> int:
    """Add float32 positions to the new buffer (the one `posed_gltf` appends last); their
    accessor's index."""
    data = positions.astype(np.float32)
    start = len(posed)
    posed += data.tobytes() + b"\0" * (-data.nbytes % 4)
    views, accessors = document.setdefault("bufferViews", []), document.setdefault("accessors", [])
    views.append({"buffer": len(document.get("buffers", [])), "byteOffset": start, "byteLength": data.nbytes})
    accessors.append({"bufferView": len(views) - 1, "componentType": 5126, "count": len(data), "type": "VEC3",
                      "min": data.min(axis=0).tolist(), "max": data.max(axis=0).tolist()})
    return len(accessors) - 1


def _glb_with(data: bytes, document: dict) -> bytes:
    """The GLB `data` with its JSON chunk replaced by `document` (the other chunks unchanged)."""
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + struct.unpack_from("<I", data, 12)[0]:]
    return struct.pack("<IIIII", GLB_MAGIC, 2, 20 + len(text) + len(rest), len(text), GLB_JSON) + text + rest


class _Accessors:
    """Reads accessors as numpy arrays: componentType, normalized, byteOffset and byteStride
    handled; a bufferView-less accessor is zeros (glTF 2.0); sparse ones are refused."""

    def __init__(self, path: Path, document: dict, glb: bytes | None):
        self.path, self.document, self.glb, self.buffers = path, document, glb, {}

    def _buffer(self, index) -> bytes:
        if index not in self.buffers:
            buffer = _item(self.path, self.document, "buffers", index)
            uri = buffer.get("uri")
            if uri is None and self.glb is not None and index == 0:       # the GLB's BIN chunk
                start = 20 + struct.unpack_from("<I", self.glb, 12)[0]
                length = struct.unpack_from("<I", self.glb, start)[0] if start + 8 <= len(self.glb) else 0
                self.buffers[index] = self.glb[start + 8:start + 8 + length]
            elif uri is None:
                raise ScanError(self.path, f"buffer {index} has no uri")
            elif uri.startswith("data:"):
                self.buffers[index] = base64.b64decode(uri.split(",", 1)[1])
            else:
                try:
                    self.buffers[index] = (self.path.parent / unquote(uri)).read_bytes()
                except OSError as err:
                    raise ScanError(self.path, f"cannot read buffer {uri}: {err.strerror or err}") from None
        return self.buffers[index]

    def __call__(self, index, width: int, integer: bool = False) -> np.ndarray:
        accessor = _item(self.path, self.document, "accessors", index)
        if "sparse" in accessor:
            raise ScanError(self.path, f"accessor {index} is sparse (not supported for skins and morph targets)")
        dtype = DTYPES.get(accessor.get("componentType"))
        count, type_width = accessor.get("count", 0), WIDTHS.get(accessor.get("type"))
        if dtype is None or type_width != width:
            raise ScanError(self.path, f"accessor {index}: componentType {accessor.get('componentType')} "
                                       f"type {accessor.get('type')} where {width} components were expected")
        if "bufferView" not in accessor:
            return np.zeros((count, width), dtype)
        view = _item(self.path, self.document, "bufferViews", accessor["bufferView"])
        buffer = self._buffer(view.get("buffer", 0))
        itemsize = np.dtype(dtype).itemsize
        stride = view.get("byteStride") or itemsize * width
        start = view.get("byteOffset", 0) + accessor.get("byteOffset", 0)
        end = start + (count - 1) * stride + itemsize * width if count else start
        limit = min(view.get("byteOffset", 0) + view.get("byteLength", 0), len(buffer))
        if end > limit:
            raise ScanError(self.path, f"accessor {index} ends at byte {end} of its buffer, past the end "
                                       f"of bufferView {accessor['bufferView']} (byte {limit})")
        values = np.ndarray((count, width), np.dtype(dtype).newbyteorder("<"), buffer, start, (stride, itemsize))
        if integer or not accessor.get("normalized"):
            return values.copy()
        if np.issubdtype(dtype, np.floating):
            return values.astype(np.float64)
        # glTF 2.0 "Animation/Accessors": unsigned c / max, signed max(c / max, -1).
        return np.maximum(values / np.iinfo(dtype).max, -1.0)
