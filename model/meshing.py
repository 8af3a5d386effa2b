"""Marching-cubes meshes of an SDF (f_Theta = 0), filled coarse-to-fine, with per-vertex albedo.

    result = extract_mesh(sdf_fn, *person_bounds(z_ref), resolution=256, vertex_colors_fn=albedo_fn)
    result.mesh            # trimesh.Trimesh in the frame of the SDF's points, or None (see result.reason)
    result.evaluations     # SDF samples actually computed (vs result.dense_evaluations = resolution^3)
    export_mesh(result.mesh, "person.ply")   # .ply / .obj / .glb with vertex colours

    sdf = field_sdf(conditioned_field, example_index=i)       # ConditionedField -> (N, 3) -> (N,)
    albedo = field_albedo(conditioned_field, example_index=i)  # (N, 3) -> (N, 3) linear [0, 1]
    result = extract_field_mesh(conditioned_field, i, resolution=256)   # both, over person_bounds

Grid. ``resolution`` samples per axis on both ends of [bounds_min, bounds_max] (spacing =
extent / (resolution - 1)), stored as a float32 numpy array on the CPU (512^3 = 512 MiB).
Only the SDF runs on ``device``, in chunks of ``chunk`` points, fp32, under no_grad with
autocast off.

Coarse-to-fine. The fine grid is cut into blocks of s fine cells per axis whose corners form
the coarse grid (about ``coarse`` samples per axis; the corners are fine samples, so their values
are exact). A block is evaluated at full resolution when its corners change sign or when the
smallest |d| of its corners is below ``band`` (default: the block diagonal; for a true SDF a
surface that passes through a block is within one diagonal of every corner). All other samples
get the coarse values trilinearly upsampled: inside such a block all 8 corners have the same sign,
so the fill has that sign and marching cubes makes no faces there. For a field that is not a true
distance (a learned f) the band can miss a block the surface enters; every such block borders an
evaluated block whose exact boundary samples disagree in sign with the fill, so the blocks around
the evaluated ones are checked and refined until none is left (``MeshResult.refine_passes``).
The output is then identical to marching cubes on the dense grid, except for components that do
not come within ``band`` of any coarse sample (isolated pieces smaller than a coarse cell).

Orientation. f is negative inside; faces wind counter-clockwise seen from outside, so trimesh's
face normals point towards increasing d and a closed mesh has positive volume. The mesh is
watertight when the zero set is closed inside the box; where the person is cut by the box the
mesh is open there (``MeshResult.open_at_boundary``).

Colours. ``vertex_colors_fn`` gives linear albedo in [0, 1] at the vertices, kept in
``mesh.vertex_attributes["albedo_linear"]`` (float32) and stored sRGB-encoded 8-bit as the
trimesh vertex colours, which PLY and OBJ readers display as-is. glTF defines COLOR_0 as linear,
so ``export_mesh`` writes the linear values to .glb / .gltf (dataprep.inputs.scans reads GLB colours as
linear and PLY/OBJ colours as sRGB, so both round-trip to the same albedo).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field as dataclass_field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import trimesh
from scipy import ndimage
from skimage import measure

from dataprep.format.colour import linear_to_srgb
from model.normalise import SCENE_HALF_EXTENT_M

SdfFn = Callable[[torch.Tensor], torch.Tensor]
ColourFn = Callable[[torch.Tensor], torch.Tensor]

# skimage's Lewiner marching cubes with gradient_direction="descent" winds faces so that their
# right-hand normals point towards increasing values (checked by tests/model/test_meshing.py).
_GRADIENT_DIRECTION = "descent"


@dataclass
class MeshResult:
    mesh: trimesh.Trimesh | None
    evaluations: int                  # SDF samples computed (coarse + refined blocks)
    dense_evaluations: int            # resolution^3: what a dense grid would have computed
    reason: str | None = None         # why mesh is None
    resolution: int = 0
    spacing: np.ndarray | None = None  # (3,) metres between samples
    d_min: float = math.nan           # over the computed samples
    d_max: float = math.nan
    blocks: int = 0                   # coarse blocks in the grid (0 for a dense fill)
    refined_blocks: int = 0           # blocks evaluated at full resolution
    refine_passes: int = 0            # passes that found blocks the band had missed
    open_at_boundary: bool = False    # the inside touches the box: the mesh is cut open there
    seconds: dict = dataclass_field(default_factory=dict)   # sdf, fill, marching_cubes, colours, total

    @property
    def fraction(self) -> float:
        return self.evaluations / max(self.dense_evaluations, 1)


def person_bounds(z_ref, half: float = SCENE_HALF_EXTENT_M) -> tuple[np.ndarray, np.ndarray]:
    """The camera-frame box that the depth normalisation covers: within +-half of (0, 0, z_ref) per axis."""
    z = np.asarray(z_ref.detach().cpu() if isinstance(z_ref, torch.Tensor) else z_ref, np.float64).reshape(-1)
    if z.size != 1:
        raise ValueError(f"person_bounds needs one z_ref, got {z.size}: pick the example's (z_ref[i])")
    z = float(z[0])
    centre = np.array([0.0, 0.0, z])
    return centre - half, centre + half


def _one_example(conditioned_field, example_index: int):
    """A ConditionedField over example i only (features, K and z_ref sliced to a batch of one)."""
    from model.fields import ConditionedField

    cf = conditioned_field
    batch = cf.features.shape[0]
    if not -batch <= example_index < batch:
        raise IndexError(f"example_index {example_index} out of range for a batch of {batch}")
    i = example_index % batch
    K = cf.K[i:i + 1] if cf.K.dim() == 3 else cf.K
    z_ref = cf.z_ref[i:i + 1] if cf.z_ref.numel() > 1 else cf.z_ref
    return ConditionedField(cf.field, cf.features[i:i + 1], K, z_ref, orthographic=cf.orthographic)


def field_sdf(conditioned_field, example_index: int = 0) -> SdfFn:
    """ConditionedField -> sdf (N, 3) camera-frame metres -> (N,) signed distance in metres for one example.

    f's d is in normalised units (model.fields); it is scaled by SCENE_HALF_EXTENT_M so that the
    coarse-to-fine band (a length in the points' frame) compares like with like.
    """
    single = _one_example(conditioned_field, example_index)
    device = single.features.device

    def sdf(points: torch.Tensor) -> torch.Tensor:
        d, _ = single(points.to(device=device, dtype=torch.float32)[None])
        return d[0] * SCENE_HALF_EXTENT_M

    return sdf


def field_albedo(conditioned_field, example_index: int = 0) -> ColourFn:
    """ConditionedField -> (N, 3) camera-frame points -> (N, 3) linear albedo in [0, 1] for one example."""
    single = _one_example(conditioned_field, example_index)
    device = single.features.device

    def albedo(points: torch.Tensor) -> torch.Tensor:
        _, a = single(points.to(device=device, dtype=torch.float32)[None])
        return a[0]

    return albedo


class _Sampler:
    """Runs sdf_fn on grid samples given by flat indices, in chunks; counts and tracks min/max."""

    def __init__(self, fn, axes, chunk, device):
        self.fn, self.axes, self.chunk, self.device = fn, axes, int(chunk), torch.device(device)
        self.shape = tuple(len(a) for a in axes)
        self.count, self.nonfinite, self.seconds = 0, 0, 0.0
        self.d_min, self.d_max = math.inf, -math.inf

    def points(self, flat: np.ndarray) -> np.ndarray:
        i, j, k = np.unravel_index(flat, self.shape)
        return np.stack([self.axes[0][i], self.axes[1][j], self.axes[2][k]], axis=-1).astype(np.float32)

    def run(self, fn, points: np.ndarray, channels: int | None) -> np.ndarray:
        out = []
        with torch.no_grad(), torch.autocast(self.device.type, enabled=False):
            for start in range(0, len(points), self.chunk):
                p = torch.from_numpy(points[start:start + self.chunk]).to(self.device)
                value = torch.as_tensor(fn(p)).detach().to(device="cpu", dtype=torch.float32).numpy()
                shape = (len(p),) if channels is None else (len(p), channels)
                out.append(value.reshape(shape))
        return np.concatenate(out) if out else np.zeros((0,) if channels is None else (0, channels), np.float32)

    def __call__(self, flat: np.ndarray, grid: np.ndarray) -> None:
        """Evaluate the samples `flat` and write them into grid (flat view)."""
        tic = time.perf_counter()
        view = grid.reshape(-1)
        for start in range(0, len(flat), self.chunk):
            part = flat[start:start + self.chunk]
            d = self.run(self.fn, self.points(part), None)
            finite = np.isfinite(d)
            self.nonfinite += int((~finite).sum())
            if finite.any():
                self.d_min = min(self.d_min, float(d[finite].min()))
                self.d_max = max(self.d_max, float(d[finite].max()))
            view[part] = d
            self.count += len(part)
        self.seconds += time.perf_counter() - tic


def _block_layout(resolution: int, coarse: int):
    """Block size s (fine cells), coarse sample indices along an axis, and each fine index's block."""
    s = max(1, math.ceil((resolution - 1) / max(coarse - 1, 1)))
    corners = np.unique(np.minimum(np.arange(0, resolution - 1 + s, s), resolution - 1))
    n_blocks = len(corners) - 1
    block_of = np.minimum(np.arange(resolution) // s, n_blocks - 1)
    return s, corners, block_of


def _upsample_axis(values: np.ndarray, axis: int, corners: np.ndarray, block_of: np.ndarray) -> np.ndarray:
    """Linear interpolation along `axis` from samples at `corners` to every fine index."""
    lo = corners[block_of]
    t = (np.arange(len(block_of)) - lo) / (corners[block_of + 1] - lo)
    shape = [1] * values.ndim
    shape[axis] = -1
    t = t.reshape(shape).astype(np.float32)
    a = np.take(values, block_of, axis=axis)
    b = np.take(values, block_of + 1, axis=axis)
    return a + (b - a) * t


def _fill_trilinear(grid: np.ndarray, coarse_values: np.ndarray, corners, block_of) -> None:
    partial = _upsample_axis(_upsample_axis(coarse_values, 2, corners, block_of), 1, corners, block_of)
    lo = corners[block_of]
    t = ((np.arange(len(block_of)) - lo) / (corners[block_of + 1] - lo)).astype(np.float32)
    for i in range(grid.shape[0]):   # the last axis-0 pass slab by slab: no resolution^3 temporaries
        a, b = partial[block_of[i]], partial[block_of[i] + 1]
        np.multiply(b - a, t[i], out=grid[i])
        grid[i] += a


def _block_slices(b, corners):
    return tuple(slice(corners[c], corners[c + 1] + 1) for c in b)


def _evaluate_blocks(blocks: np.ndarray, corners, grid, exact, sampler) -> None:
    """Evaluate every not-yet-exact sample of the given blocks (K, 3) at full resolution."""
    flat = []
    shape = grid.shape
    for b in blocks:
        sl = _block_slices(b, corners)
        todo = ~exact[sl]
        if todo.any():
            local = np.nonzero(todo)
            flat.append(np.ravel_multi_index(tuple(l + s.start for l, s in zip(local, sl)), shape))
            exact[sl] = True
    if flat:
        sampler(np.concatenate(flat), grid)


def _missed_blocks(candidates: np.ndarray, corners, grid, exact, block_sign) -> list:
    """Unrefined blocks whose exact (neighbour-evaluated) samples disagree with their fill sign."""
    missed = []
    for b in candidates:
        sl = _block_slices(b, corners)
        known = exact[sl]
        if not known.any():
            continue
        values = grid[sl][known]
        if (values <= 0).any() if block_sign[tuple(b)] > 0 else (values >= 0).any():
            missed.append(b)
    return missed


def extract_mesh(sdf_fn: SdfFn, bounds_min, bounds_max, resolution: int = 256, *, coarse: int | None = 32,
                 chunk: int = 65536, band: float | None = None, device="cpu",
                 vertex_colors_fn: ColourFn | None = None) -> MeshResult:
    """Marching cubes at level 0 of sdf_fn over the box, on resolution^3 samples filled coarse-to-fine.

    sdf_fn: torch (N, 3) float32 points on `device` (the box's frame) -> (N,) signed distances, negative
    inside. coarse: about how many coarse samples per axis (None, or >= resolution: evaluate the dense
    grid). band: refine blocks whose smallest corner |d| is below this (default: the block diagonal).
    vertex_colors_fn: (N, 3) points -> (N, 3) linear albedo in [0, 1] at the vertices.
    Returns a MeshResult; mesh is None (with reason) when the samples have no zero crossing, are not
    finite, or marching cubes finds no surface.
    """
    t_start = time.perf_counter()
    lo, hi = np.asarray(bounds_min, np.float64).reshape(3), np.asarray(bounds_max, np.float64).reshape(3)
    resolution = int(resolution)
    if resolution < 2 or not (hi > lo).all():
        raise ValueError(f"need resolution >= 2 and bounds_max > bounds_min, got {resolution}, {lo}, {hi}")
    axes = [np.linspace(lo[a], hi[a], resolution) for a in range(3)]
    spacing = (hi - lo) / (resolution - 1)
    shape = (resolution,) * 3
    sampler = _Sampler(sdf_fn, axes, chunk, device)
    result = MeshResult(None, 0, resolution ** 3, resolution=resolution, spacing=spacing)
    grid = np.empty(shape, np.float32)
    t_fill = 0.0

    dense = coarse is None or coarse >= resolution
    mc_mask = None
    if dense:
        for start in range(0, grid.size, sampler.chunk):
            sampler(np.arange(start, min(start + sampler.chunk, grid.size)), grid)
    else:
        s, corners, block_of = _block_layout(resolution, int(coarse))
        n = len(corners) - 1
        result.blocks = n ** 3
        exact = np.zeros(shape, bool)
        coarse_flat = np.ravel_multi_index(np.meshgrid(corners, corners, corners, indexing="ij"), shape).ravel()
        sampler(coarse_flat, grid)
        values = grid[np.ix_(corners, corners, corners)].copy()             # (n+1)^3 exact corner values
        if sampler.nonfinite == 0:
            tic = time.perf_counter()
            _fill_trilinear(grid, values, corners, block_of)
            t_fill += time.perf_counter() - tic
            exact[np.ix_(corners, corners, corners)] = True
            # The 8 corners of each block.
            corner_views = [values[i:i + n, j:j + n, k:k + n] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
            vmin = np.minimum.reduce(corner_views)
            vmax = np.maximum.reduce(corner_views)
            amin = np.minimum.reduce([np.abs(v) for v in corner_views])
            band_ = float(np.linalg.norm(spacing * s)) if band is None else float(band)
            refine = ((vmin <= 0) & (vmax >= 0)) | (amin < band_)
            block_sign = np.where(vmin > 0, 1, -1).astype(np.int8)      # of blocks without a sign change
            done = np.zeros_like(refine)
            new = refine
            while new.any():
                _evaluate_blocks(np.argwhere(new), corners, grid, exact, sampler)
                done |= new
                candidates = ndimage.binary_dilation(done, np.ones((3, 3, 3), bool)) & ~done
                missed = _missed_blocks(np.argwhere(candidates), corners, grid, exact, block_sign)
                new = np.zeros_like(done)
                if missed:
                    new[tuple(np.array(missed).T)] = True
                    result.refine_passes += 1
                if sampler.nonfinite:
                    break
            result.refined_blocks = int(done.sum())
            # Marching cubes only visits the cells of refined blocks: every cell with a sign change lies in
            # one, so the faces are those of the full grid. skimage 0.26 visits the cell whose *highest*
            # corner is a True sample; the mask holds both the lowest and the highest corner of each such
            # cell so that it does not depend on that convention (the extra cells border refined blocks
            # and have no sign change).
            mc_mask = done[np.ix_(block_of, block_of, block_of)]
            mc_mask[1:, 1:, 1:] |= mc_mask[:-1, :-1, :-1].copy()

    result.evaluations, result.d_min, result.d_max = sampler.count, sampler.d_min, sampler.d_max
    result.seconds.update(sdf=sampler.seconds, fill=t_fill)
    if sampler.nonfinite:
        result.reason = f"SDF returned {sampler.nonfinite} non-finite values"
        return _finish(result, t_start)
    if not (sampler.d_min < 0 < sampler.d_max):
        result.reason = (f"SDF has no zero crossing in the box: min d = {sampler.d_min:.6g}, "
                         f"max d = {sampler.d_max:.6g} over {sampler.count} samples in "
                         f"[{', '.join(f'{v:.3g}' for v in lo)}] .. [{', '.join(f'{v:.3g}' for v in hi)}]")
        return _finish(result, t_start)
    result.open_at_boundary = bool(min(grid[0].min(), grid[-1].min(), grid[:, 0].min(), grid[:, -1].min(),
                                       grid[:, :, 0].min(), grid[:, :, -1].min()) <= 0)

    tic = time.perf_counter()
    try:
        verts, faces, _, _ = measure.marching_cubes(grid, level=0.0, gradient_direction=_GRADIENT_DIRECTION,
                                                    allow_degenerate=False, mask=mc_mask)
    except (RuntimeError, ValueError) as error:
        result.reason = f"marching cubes found no surface: {error}"
        return _finish(result, t_start)
    result.seconds["marching_cubes"] = time.perf_counter() - tic
    del grid
    vertices = verts.astype(np.float64) * spacing + lo
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces.astype(np.int64), process=False)

    if vertex_colors_fn is not None:
        tic = time.perf_counter()
        albedo = sampler.run(vertex_colors_fn, vertices.astype(np.float32), 3)
        set_vertex_albedo(mesh, albedo)
        result.seconds["colours"] = time.perf_counter() - tic
    result.mesh = mesh
    return _finish(result, t_start)


def _finish(result: MeshResult, t_start: float) -> MeshResult:
    result.seconds["total"] = time.perf_counter() - t_start
    return result


def set_vertex_albedo(mesh: trimesh.Trimesh, albedo_linear) -> None:
    """Store linear albedo (V, 3) in [0, 1]: vertex_attributes["albedo_linear"] and sRGB 8-bit vertex colours."""
    linear = np.clip(np.nan_to_num(np.asarray(albedo_linear, np.float32).reshape(-1, 3)), 0.0, 1.0)
    if len(linear) != len(mesh.vertices):
        raise ValueError(f"{len(linear)} colours for {len(mesh.vertices)} vertices")
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_rgba8(linear_to_srgb(linear)))
    mesh.vertex_attributes["albedo_linear"] = linear


def _rgba8(values: np.ndarray) -> np.ndarray:
    rgb = np.round(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)


def extract_field_mesh(conditioned_field, example_index: int = 0, resolution: int = 256, *,
                       colours: bool = True, half: float = SCENE_HALF_EXTENT_M, **kwargs) -> MeshResult:
    """Mesh of one example of a ConditionedField over person_bounds(z_ref), with its albedo as vertex colours."""
    z_ref = conditioned_field.z_ref
    z = z_ref[example_index if z_ref.numel() > 1 else 0]
    kwargs.setdefault("device", conditioned_field.features.device)
    return extract_mesh(field_sdf(conditioned_field, example_index), *person_bounds(z, half), resolution,
                        vertex_colors_fn=field_albedo(conditioned_field, example_index) if colours else None,
                        **kwargs)


def export_mesh(mesh: trimesh.Trimesh, path) -> Path:
    """Write .ply (binary), .obj or .glb/.gltf with vertex colours; returns the path.

    PLY/OBJ get the sRGB 8-bit vertex colours; glTF gets linear 8-bit COLOR_0 (from
    vertex_attributes["albedo_linear"] when present), as the glTF specification defines it.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    linear = mesh.vertex_attributes.get("albedo_linear")
    if suffix == ".ply":
        # Extra per-vertex properties (albedo_linear) would be written too; keep the file plain RGB.
        plain = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=_colours_or_none(mesh), process=False)
        data = plain.export(file_type="ply", encoding="binary")
    elif suffix == ".obj":
        plain = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=_colours_or_none(mesh), process=False)
        data = plain.export(file_type="obj", include_normals=False, include_color=True, include_texture=False)
    elif suffix in (".glb", ".gltf"):
        colours = _rgba8(np.asarray(linear)) if linear is not None else _colours_or_none(mesh)
        plain = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False)
        data = plain.export(file_type=suffix[1:])
    else:
        raise ValueError(f"unsupported mesh format {path.suffix!r} (use .ply, .obj or .glb)")
    if isinstance(data, dict):      # .gltf: the json plus buffers; write them next to it
        for name, blob in data.items():
            (path.parent / (path.name if name == "model.gltf" else name)).write_bytes(blob)
    else:
        path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


def _colours_or_none(mesh: trimesh.Trimesh):
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        return np.asarray(visual.vertex_colors)
    return None
