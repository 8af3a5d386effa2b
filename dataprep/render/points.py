"""3D point samples for the paper's deterministic losses, for one example, in its camera frame.

DiffHuman (supplementary, "Deterministic 3D losses", following PIFu and PHORHUM) supervises
the SDF, albedo and normal fields at points sampled on the ground-truth surface (SDF = 0 there),
the sign of the SDF at points around the surface (inside/outside, binary cross-entropy), and
the albedo at those near-surface points, approximated by the albedo of the nearest point of the
ground-truth surface. This module produces exactly those samples:

- on-surface points: area-weighted random faces, uniform barycentrics; each carries the outward
  shading normal and the albedo there;
- near points: on-surface points moved by isotropic Gaussian offsets, one batch per scale in
  ``PointSettings.sigmas_m``, plus points uniform in the scan's padded bounding box; each
  carries an inside label and the albedo of its nearest surface point.

Conventions:

- Points are drawn in the scan's (canonical/world) frame, then mapped into the example's camera
  frame (OpenCV: +x right, +y down, +z forward, metres) by ``Camera.world_to_camera``; normals
  are rotated only. ``camera.camera_to_world`` takes them back.
- Normals are the renderer's shading normals: the crease-split vertex normals of
  ``normals.shading_normals`` (the same that ``scene.build_mesh`` gives Mitsuba), interpolated
  over the same faces with the barycentrics and renormalised, so they match the rendered maps.
- Albedo follows the renderer's filter: a texture is read with bilinear filtering at the
  interpolated UV, texel centres at (u W - 0.5, (1 - v) H - 0.5) in (column, row) with row 0 the
  image's top row (``Scan.uv`` has v = 0 at the bottom) and repeat wrapping, which is what
  Mitsuba's ``bitmap`` with ``filter_type = "bilinear"`` and ``wrap_mode = "repeat"`` computes
  (``scene.build_mesh``); vertex colours are interpolated with the barycentrics, as Mitsuba's
  ``mesh_attribute`` does. A texture wins over vertex colours when a scan has both, as in the
  scene builder.
- Inside labels use the generalised winding number (libigl's fast winding number, Barill et al.
  2018): inside where w > 0.5. It degrades gracefully on holes and open boundaries (w varies
  smoothly across a hole instead of flipping whole rays as ray parity does) and on overlapping
  closed parts that were concatenated rather than unioned (w >= 1 in the overlap, still inside).
  Labels are only as good as the surface: points within a fraction of a millimetre of it, or
  near a hole, can go either way. The fast winding number runs at a coarse accuracy
  (``WINDING_ACCURACY``) and the few points whose value lies near the threshold are evaluated
  again at a fine one (``WINDING_RECHECK_*``): see ``PointSampler.winding_numbers``.
- Determinism: every random number comes from ``np.random.default_rng(seed)``, split into one
  child stream per batch (surface, uniform, each sigma), so the output depends on the seed and
  the settings only; changing one count does not reshuffle the other batches, and a batch's
  first k points stay the same when its count grows. Adding a sigma changes no earlier batch.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dataprep.render.cameras import Camera
from dataprep.inputs.normals import ShadingNormals, shading_normals
from dataprep.inputs.scan import Scan

# Inside labels: libigl's fast winding number (Barnes-Hut) uses a face cluster's far-field expansion
# when the query is farther than accuracy_scale x the cluster's radius, so a SMALLER scale is
# faster and less exact (libigl's default is 2). 1.5 is fast with an error well below the 0.5
# threshold; points whose coarse w lies within WINDING_RECHECK_BAND of 0.5 are evaluated again at
# WINDING_RECHECK_ACCURACY, so a label differs from the exact one only where the coarse error
# exceeds the band or the exact w is within ~5e-4 of 0.5 (errors, timings and the holed-scan check:
# docs/performance.md, "Render: the points stage").
WINDING_ACCURACY = 1.5
WINDING_RECHECK_BAND = 0.25
WINDING_RECHECK_ACCURACY = 4.0
# libigl splits a query set into one contiguous slice per thread. Our near points come ordered by
# kind (close Gaussian offsets, wide ones, then uniform points far from the surface), which cost
# the two queries very differently, so one thread would finish long before the other. A fixed
# shuffle of the query order (results put back in place: each query is independent, so the values
# are bit-identical) balances the slices; it gains where the finishing thread has the cores to
# itself (docs/performance.md, "Render: the points stage").
_QUERY_ORDER_SEED = 0x9E3779B9

@dataclass
class PointSettings:
    """How many points of each kind to draw for one example (render job spec ``[points]``)."""

    # On-surface points (SDF, normal and albedo supervision), drawn area-weighted over the faces.
    surface: int = 4096
    # Near-surface points per Gaussian scale: a fresh on-surface point plus an isotropic offset.
    near_per_sigma: int = 2048
    # Standard deviation of each Gaussian offset scale, metres (per axis, isotropic).
    sigmas_m: tuple[float, ...] = (0.01, 0.05)
    # Points uniform in the scan's axis-aligned bounding box, padded by bbox_padding_m.
    uniform: int = 512
    # Padding added to every side of the bounding box for the uniform points, metres.
    bbox_padding_m: float = 0.05

    def __post_init__(self):
        # TOML gives lists; keep a hashable, comparable tuple of floats.
        if isinstance(self.sigmas_m, (list, tuple, np.ndarray)):
            try:
                self.sigmas_m = tuple(float(s) for s in self.sigmas_m)
            except (TypeError, ValueError):
                pass  # validate() names the field

    @property
    def near(self) -> int:
        """Number of near points (Gaussian batches then uniform points)."""
        return len(self.sigmas_m) * self.near_per_sigma + self.uniform

    def validate(self) -> "PointSettings":
        for name in ("surface", "near_per_sigma", "uniform"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"points.{name} must be an integer, got {value!r}")
            if value < 0:
                raise ValueError(f"points.{name} must be >= 0, got {value}")
        if not isinstance(self.sigmas_m, tuple) or not all(isinstance(s, float) for s in self.sigmas_m):
            raise ValueError(f"points.sigmas_m must be a list of numbers, got {self.sigmas_m!r}")
        for s in self.sigmas_m:
            if not np.isfinite(s) or s <= 0:
                raise ValueError(f"points.sigmas_m must all be finite and > 0, got {list(self.sigmas_m)}")
        if len(self.sigmas_m) > 254:
            raise ValueError(f"points.sigmas_m has {len(self.sigmas_m)} scales; near_kind is uint8 (at most 254)")
        pad = self.bbox_padding_m
        if isinstance(pad, bool) or not isinstance(pad, (int, float)) or not np.isfinite(pad) or pad < 0:
            raise ValueError(f"points.bbox_padding_m must be a finite number >= 0, got {pad!r}")
        return self


def texture_lookup(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear, repeat-wrapped texture lookup, the same filter as the renderer's bitmap.

    ``texture`` (H, W, C) top row first; ``uv`` (N, 2) with v = 0 at the texture's bottom row
    (``Scan.uv``). Texel (row i, column j) has its centre at u = (j + 0.5) / W,
    v = 1 - (i + 0.5) / H; coordinates outside [0, 1] repeat.
    """
    texture = np.asarray(texture)
    h, w = texture.shape[:2]
    # One flat gather per corner (row * W + column) instead of a 2-D fancy index: the same texels,
    # faster (docs/performance.md, "Render: the points stage").
    texels = texture.reshape(h * w, *texture.shape[2:])
    uv = np.asarray(uv, np.float64)
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    c0, c1 = np.mod(x0, w), np.mod(x0 + 1, w)
    r0, r1 = np.mod(y0, h) * w, np.mod(y0 + 1, h) * w
    texel = lambda index: texels.take(index, axis=0).astype(np.float64)  # noqa: E731
    top = texel(r0 + c0) * (1 - fx) + texel(r0 + c1) * fx
    bottom = texel(r1 + c0) * (1 - fx) + texel(r1 + c1) * fx
    return top * (1 - fy) + bottom * fy


def _barycentric(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N, 3) of ``points`` (N, 3) projected onto triangles ``tri`` (N, 3, 3).

    Degenerate triangles get (1, 0, 0)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    denom = d00 * d11 - d01 * d01
    ok = denom > 1e-300 * np.maximum(d00 * d11, 1e-300)
    safe = np.where(ok, denom, 1.0)
    beta = np.where(ok, (d11 * d20 - d01 * d21) / safe, 0.0)
    gamma = np.where(ok, (d00 * d21 - d01 * d20) / safe, 0.0)
    bary = np.clip(np.stack([1.0 - beta - gamma, beta, gamma], axis=1), 0.0, None)
    return bary / bary.sum(axis=1, keepdims=True)


@dataclass
class _Surface:
    """What the samplers need of a scan, computed once (per scan, not per view)."""

    vertices: np.ndarray        # (V, 3) float64
    faces: np.ndarray           # (F, 3) int64
    cumulative_area: np.ndarray  # (F,) float64, cumulative face areas
    face_unit: np.ndarray       # (F, 3) geometric unit normals (fallback for cancelling normals)
    lo: np.ndarray              # (3,) the vertices' axis-aligned bounding box
    hi: np.ndarray              # (3,)
    texture: np.ndarray | None  # (H, W, C) contiguous (so texture_lookup's flat view never copies), or None
    uv: np.ndarray | None       # (V, 2) float64, with the texture
    colours: np.ndarray | None  # (V, C) float64 vertex colours, used when there is no texture
    shading: ShadingNormals | None = field(default=None)  # crease-split shading normals

    @classmethod
    def of(cls, scan: Scan) -> "_Surface":
        vertices = np.ascontiguousarray(scan.vertices, np.float64)
        faces = np.ascontiguousarray(scan.faces, np.int64)
        if len(faces) == 0:
            raise ValueError(f"scan {scan.scan_id} has no faces to sample points on")
        tri = vertices[faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        double_area = np.linalg.norm(cross, axis=1)
        cumulative = np.cumsum(double_area)
        if not np.isfinite(cumulative[-1]) or cumulative[-1] <= 0:
            raise ValueError(f"scan {scan.scan_id} has zero (or non-finite) surface area")
        face_unit = cross / np.maximum(double_area, 1e-300)[:, None]
        # A texture wins over vertex colours when a scan has both, as in the scene builder
        # (PointSampler has checked that the scan has one or the other: Scan.has_albedo).
        textured = scan.texture is not None and scan.uv is not None
        return cls(vertices, faces, cumulative, face_unit, vertices.min(axis=0), vertices.max(axis=0),
                   np.ascontiguousarray(scan.texture) if textured else None,
                   np.asarray(scan.uv, np.float64) if textured else None,
                   None if textured else np.asarray(scan.vertex_colors, np.float64))

    def sample(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n area-weighted surface points: (face (n,), barycentrics (n, 3), points (n, 3))."""
        # One row of three uniforms per point, so the first k points do not depend on n.
        r = rng.random((n, 3))
        total = self.cumulative_area[-1]
        face = np.searchsorted(self.cumulative_area, r[:, 0] * total, side="right")
        face = np.minimum(face, len(self.faces) - 1)  # guards r * total rounding up to total
        r1, r2 = r[:, 1], r[:, 2]
        s = np.sqrt(r1)
        bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
        points = np.einsum("nk,nkc->nc", bary, self.vertices[self.faces[face]])
        return face, bary, points

    def shading_normal(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        if self.shading is None:
            self.shading = shading_normals(self.vertices, self.faces)
        # The split mesh's faces: same order and positions as ours, with the normals Mitsuba gets.
        n = np.einsum("nk,nkc->nc", bary, self.shading.normals[self.shading.faces[face]])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        # Vertex normals that (almost) cancel inside a face: fall back to the face's own normal.
        return np.where(length > 1e-8, n / np.maximum(length, 1e-300), self.face_unit[face])

    def albedo(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Linear albedo (N, 3) at barycentric coordinates ``bary`` (N, 3) of faces ``face`` (N,)."""
        corners = self.faces[face]
        if self.texture is not None:
            uv = np.einsum("nk,nkc->nc", bary, self.uv[corners])
            values = texture_lookup(self.texture, uv)  # gathers texels, no copy of the whole image
        else:
            values = np.einsum("nk,nkc->nc", bary, self.colours[corners])
        return np.clip(values[:, :3], 0.0, 1.0)


def _balanced(query, points: np.ndarray, order: np.ndarray):
    """``query(points)`` run on the points in ``order`` (a permutation), results put back in place.

    Each query is independent, so the results are bit-identical to ``query(points)``; only the
    split into libigl's per-thread slices changes (see ``_QUERY_ORDER_SEED``)."""
    results = query(np.ascontiguousarray(points[order]))
    placed = []
    for result in (results if isinstance(results, tuple) else (results,)):
        result = np.asarray(result)
        back = np.empty_like(result)
        back[order] = result
        placed.append(back)
    return tuple(placed) if isinstance(results, tuple) else placed[0]


class PointSampler:
    """The point samples of one scan for any camera and seed, with everything that depends only
    on the scan built once: face areas, bounding box, albedo arrays, shading normals and libigl's
    search trees (an AABB tree for nearest surface points, a BVH for winding numbers). A render
    worker keeps one per scan; rebuilding the trees for every view cost ~35 ms of ~200 ms per
    example on a 31k-face scan (docs/performance.md). Results are bit-identical to building them
    per call.
    """

    def __init__(self, scan: Scan, normals: ShadingNormals | None = None):
        import igl

        if not scan.has_albedo:
            raise ValueError(f"scan {scan.scan_id} has no albedo (neither texture + uv nor vertex colours)")
        self.scan = scan
        self.surface = _Surface.of(scan)
        if normals is not None:
            if not normals.fits(self.surface.faces):
                raise ValueError(f"normals were computed for another mesh than scan {scan.scan_id}")
            self.surface.shading = normals
        self.nearest = igl.AABB()
        self.nearest.init(self.surface.vertices, self.surface.faces)
        self.winding = igl.FastWindingNumberBVH()
        self.winding.init(self.surface.vertices, self.surface.faces)
        self._orders: dict[int, np.ndarray] = {}

    def _order(self, n: int) -> np.ndarray:
        """The fixed query order for n points (a permutation that does not depend on the seed)."""
        if n not in self._orders:
            self._orders[n] = np.random.default_rng(_QUERY_ORDER_SEED).permutation(n)
        return self._orders[n]

    def winding_numbers(self, points: np.ndarray) -> np.ndarray:
        """Generalised winding numbers (N,) of world-frame ``points`` (N, 3), float64.

        libigl's fast winding number at ``WINDING_ACCURACY``; values within
        ``WINDING_RECHECK_BAND`` of 0.5 are replaced by a second evaluation at
        ``WINDING_RECHECK_ACCURACY``, so the inside label (w > 0.5) is decided at the fine
        accuracy wherever it is in doubt."""
        points = np.ascontiguousarray(points, np.float64)
        if not len(points):
            return np.zeros(0)
        w = _balanced(lambda q: self.winding.winding_number(q, WINDING_ACCURACY), points, self._order(len(points)))
        unsure = np.flatnonzero(np.abs(w - 0.5) < WINDING_RECHECK_BAND)
        if len(unsure):
            w[unsure] = self.winding.winding_number(np.ascontiguousarray(points[unsure]), WINDING_RECHECK_ACCURACY)
        return w

    def nearest_surface(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest surface point of each world-frame point: (squared distance (N,), face (N,), point (N, 3))."""
        points = np.ascontiguousarray(points, np.float64)
        s = self.surface
        d2, face, closest = _balanced(lambda q: self.nearest.squared_distance(s.vertices, s.faces, q),
                                      points, self._order(len(points)))
        return d2, np.asarray(face, np.int64).ravel(), np.asarray(closest, np.float64).reshape(-1, 3)

    def draw(self, settings: PointSettings, seed: int) -> dict[str, np.ndarray]:
        """The random part of one example, in the scan's frame: surface face (Ns,), barycentrics
        (Ns, 3) and points (Ns, 3); near points (Nn, 3) and their kinds (Nn,)."""
        settings.validate()
        surface = self.surface
        sigmas = tuple(settings.sigmas_m)
        rng_surface, rng_uniform, *rng_sigmas = np.random.default_rng(seed).spawn(2 + len(sigmas))

        face, bary, surface_xyz = surface.sample(rng_surface, settings.surface)
        near, kinds = [], []
        for k, (rng, sigma) in enumerate(zip(rng_sigmas, sigmas)):
            rng_base, rng_offset = rng.spawn(2)
            _, _, base = surface.sample(rng_base, settings.near_per_sigma)
            near.append(base + rng_offset.normal(0.0, sigma, size=base.shape))
            kinds.append(np.full(settings.near_per_sigma, k, np.uint8))
        lo = surface.lo - settings.bbox_padding_m
        hi = surface.hi + settings.bbox_padding_m
        near.append(lo + rng_uniform.random((settings.uniform, 3)) * (hi - lo))
        kinds.append(np.full(settings.uniform, len(sigmas), np.uint8))
        return {"face": face, "bary": bary, "surface_xyz": surface_xyz,
                "near_xyz": np.ascontiguousarray(np.concatenate(near, axis=0)), "near_kind": np.concatenate(kinds)}

    def finish(self, drawn: dict[str, np.ndarray], camera: Camera, winding: np.ndarray | None,
               nearest: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> dict[str, np.ndarray]:
        """The example's arrays (``dataprep.format.point_arrays.POINT_ARRAYS``) from ``draw``'s output and the two queries
        of its near points (``winding_numbers``, ``nearest_surface``; None when there are no near
        points), in ``camera``'s frame. The queries may come from one call for many examples."""
        surface = self.surface
        face, bary = drawn["face"], drawn["bary"]
        surface_normal = surface.shading_normal(face, bary)
        surface_albedo = surface.albedo(face, bary)
        near_xyz = drawn["near_xyz"]
        if len(near_xyz):
            near_inside = (winding > 0.5).astype(np.uint8)
            _, near_face, closest = nearest
            near_bary = _barycentric(closest, surface.vertices[surface.faces[near_face]])
            near_albedo = surface.albedo(near_face, near_bary)
        else:
            near_inside = np.zeros(0, np.uint8)
            near_albedo = np.zeros((0, 3))

        rotation = np.asarray(camera.cam_to_world, np.float64)[:3, :3]
        f32 = lambda a: np.ascontiguousarray(a, np.float32).reshape(-1, 3)  # noqa: E731
        return {
            "surface_xyz": f32(camera.world_to_camera(drawn["surface_xyz"])),
            "surface_normal": f32(surface_normal @ rotation),
            "surface_albedo": f32(surface_albedo),
            "near_xyz": f32(camera.world_to_camera(near_xyz)),
            "near_inside": near_inside,
            "near_albedo": f32(near_albedo),
            "near_kind": drawn["near_kind"],
        }

    def sample(self, camera: Camera, settings: PointSettings, seed: int) -> dict[str, np.ndarray]:
        """The point samples of one example (``dataprep.format.point_arrays.POINT_ARRAYS``), in ``camera``'s frame."""
        drawn = self.draw(settings, seed)  # validates the settings
        near_xyz = drawn["near_xyz"]
        if not len(near_xyz):
            return self.finish(drawn, camera, None, None)
        return self.finish(drawn, camera, self.winding_numbers(near_xyz), self.nearest_surface(near_xyz))


def sample_points(scan: Scan, camera: Camera, settings: PointSettings, seed: int, *,
                  normals: ShadingNormals | None = None) -> dict[str, np.ndarray]:
    """The point samples of one example (``dataprep.format.point_arrays.POINT_ARRAYS``), in ``camera``'s frame.

    Deterministic in (scan, camera, settings, seed): all randomness comes from
    ``np.random.default_rng(seed)``. ``normals`` may pass in
    ``normals.shading_normals(scan.vertices, scan.faces)`` already computed for the scene; it is
    checked against the scan's faces. For many views of one scan, keep a :class:`PointSampler`.
    """
    return PointSampler(scan, normals).sample(camera, settings, seed)  # sample() validates the settings
