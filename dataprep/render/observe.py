"""Pixel-aligned geometry maps from our own rays through pixel centres.

Not from Mitsuba's ``aov`` integrator: its depth is the ray distance offset by the near clip and
its samples are averaged across silhouettes (docs/format.md, "Geometry maps are exact surface samples"). One ray per pixel centre gives exact,
unfiltered surface samples, so a silhouette pixel is either fully surface or fully background.

Back maps come from the inverted z-buffer: for each pixel, a reversed ray on the same line,
starting beyond the scan's bounding sphere and travelling toward the camera, whose first hit
is therefore the farthest surface on that line. We never walk successive hits with
``spawn_ray``, which offsets along the normal and picks wrong triangles at grazing angles.

Watertightness (docs/format.md, "Rays through mesh edges"): Mitsuba's ray-triangle test is not
watertight, so a ray through a shared edge or vertex can miss both triangles: the front ray then
lands on a farther surface, or the back ray on a nearer one, or either misses. Such a ray cannot
be told apart from a good one by its own hit, but it leaves a trace that can: the other ray on
its line disagrees (one hit, one miss; the front farther than the back), the hit surface faces
away from the ray (on a closed mesh the first hit from outside always faces the ray), or the
depth is a one-pixel pit (front) or peak (back) against both neighbours on a row or a column, or
a miss between two hits. Only those pixels are traced again, with four rays offset by
``RETRACE_OFFSET_PX`` (far below a pixel, far above float32 rounding), and each side keeps the
nearest surface among the five (front) or the farthest (back). Every other pixel keeps its one
ray through the pixel centre, bit for bit.

Speed (docs/performance.md): the front and the back rays of every pixel are one wavefront of
2 H W rays, generated, traced, shaded for albedo and mapped into the camera frame in one Dr.Jit
kernel; only the output channels come back to numpy. Ray set-up and the camera-frame
transform run in float64 (the ``Camera`` convention's arithmetic, as ``Camera.pixel_rays`` and
``Camera.world_to_camera`` do it), and every per-view value is an opaque JIT variable, so later
views reuse the compiled kernel.
"""
from __future__ import annotations

import numpy as np

from dataprep.render.cameras import Camera
from dataprep.render.scene import RenderScene
from dataprep.render.timing import Timings
from dataprep.variant import mitsuba

CHANNELS = 7  # per ray: albedo rgb, camera-frame normal xyz, depth
DEPTH = 6     # the depth channel's index
# Re-trace offsets in pixels: four directions 90 degrees apart, none along a row, a column or a
# diagonal (so a ray on an edge in any of those directions leaves it), 1/1000 of a pixel long.
RETRACE_OFFSET_PX = 1e-3
_DIRECTION = np.array([1.0, 0.37]) / np.hypot(1.0, 0.37)
RETRACE_OFFSETS = RETRACE_OFFSET_PX * np.array(
    [[_DIRECTION[0], _DIRECTION[1]], [-_DIRECTION[1], _DIRECTION[0]],
     [-_DIRECTION[0], -_DIRECTION[1]], [_DIRECTION[1], -_DIRECTION[0]]])
PIT_FOOTPRINTS = 1.0  # a depth pit or peak deeper than this many pixel footprints is suspicious
# An offset ray replaces the pixel-centre ray's hit only when nearer (front) / farther (back) by
# more than this many footprints: a 1/1000-pixel offset moves a hit on one surface by less
# (0.03 footprints at 88 degrees incidence), a slip to another surface by more.
KEEP_FOOTPRINTS = 0.05


def _trace(rs: RenderScene, camera: Camera, lanes: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None):
    """Trace rays and return (valid (L,) bool, values (7, L) float64, hit from behind (L,) bool).

    Without `lanes`: the front ray of every pixel then its back ray (L = 2 H W), through the
    pixel centres. With `lanes` = (pixel, back, du, dv): one ray per entry, for that pixel (row
    major), side, and offset in pixels from its centre.
    """
    mi = mitsuba()
    import drjit as dr

    f64 = lambda value: dr.opaque(mi.Float64, float(value))  # noqa: E731 - no literal, no recompile
    h, w = camera.height, camera.width
    n = h * w
    R = [[f64(camera.cam_to_world[i, j]) for j in range(3)] for i in range(3)]
    C = [f64(c) for c in camera.cam_to_world[:3, 3]]
    fx, fy, cx, cy = (f64(camera.K[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))

    if lanes is None:
        lane = dr.arange(mi.UInt32, 2 * n)
        back = lane >= n
        pixel = dr.select(back, lane - n, lane)
        u, v = mi.Float64(pixel % w), mi.Float64(pixel // w)
    else:
        pixel_np, back_np, du, dv = lanes
        pixel, back = mi.UInt32(pixel_np.astype(np.uint32)), mi.Bool(back_np.astype(bool))
        u = mi.Float64(pixel % w) + mi.Float64(np.asarray(du, np.float64))
        v = mi.Float64(pixel // w) + mi.Float64(np.asarray(dv, np.float64))
    a, b = (u - cx) / fx, (v - cy) / fy  # camera-frame x, y of the ray (direction or origin)
    rotate = lambda x, y, z: [R[i][0] * x + R[i][1] * y + R[i][2] * z for i in range(3)]  # noqa: E731
    if camera.model == "perspective":
        d = rotate(a, b, 1.0)
        length = dr.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        d = [c / length for c in d]
        o = list(C)
    else:
        o = [p + c for p, c in zip(rotate(a, b, 0.0), C)]
        d = [R[0][2], R[1][2], R[2][2]]
    # Back rays start beyond the bounding sphere on the same line and point back at the camera.
    centre = [f64(c) for c in rs.centre]
    offset = [oc - c for oc, c in zip(o, centre)]
    far = dr.sqrt(sum(x * x for x in offset)) + f64(rs.radius * 1.01 + 1e-3)
    origin = [dr.select(back, oc + dc * far, oc) for oc, dc in zip(o, d)]
    direction = [dr.select(back, -dc, dc) for dc in d]

    ray = mi.Ray3f(mi.Point3f(*(mi.Float(c) for c in origin)), mi.Vector3f(*(mi.Float(c) for c in direction)))
    ray.maxt = dr.select(back, mi.Float(far), dr.inf)
    si = rs.mi_scene.ray_intersect(ray)
    valid = si.is_valid()
    albedo = si.bsdf().eval_diffuse_reflectance(si, valid)
    # Depth from the float64 ray and the hit distance: the float32 si.p of a far-away back ray
    # carries that ray's large origin's rounding error.
    t = mi.Float64(dr.select(valid, si.t, 0.0))
    depth = sum((oc + dc * t - c) * R[i][2] for i, (oc, dc, c) in enumerate(zip(origin, direction, C)))
    normal = [mi.Float64(c) for c in si.sh_frame.n]
    n_cam = [normal[0] * R[0][j] + normal[1] * R[1][j] + normal[2] * R[2][j] for j in range(3)]  # R^T n
    inverse = 1.0 / dr.maximum(dr.sqrt(n_cam[0] * n_cam[0] + n_cam[1] * n_cam[1] + n_cam[2] * n_cam[2]), 1e-12)
    # Normals and depth leave in float64: the EXR stores normals as half, and rounding to float32
    # on the way would round twice (a half-ulp off in ~1 of 10^6 values).
    channels = [mi.Float64(dr.clip(c, 0.0, 1.0)) for c in albedo] + [c * inverse for c in n_cam] + [depth]
    channels = [dr.select(valid, c, 0.0) for c in channels]
    from_behind = valid & (dr.dot(si.n, ray.d) > 0)   # geometric normal along the ray
    dr.eval(valid, from_behind, *channels)
    # Channel-major: each channel is one contiguous copy. Interleaving them into (L, 7) would touch
    # every cache line for each column (as slow as the kernel itself: docs/performance.md,
    # "What was optimised, and by how much").
    values = np.empty((CHANNELS, len(valid)), np.float64)
    for k, channel in enumerate(channels):
        values[k] = np.asarray(channel)
    return np.asarray(valid, dtype=bool), values, np.asarray(from_behind, dtype=bool)


def _inner(axis: int, offset: int) -> tuple[slice, slice]:
    """Index of the pixels one step `offset` along `axis` from the inner pixels (not the border)."""
    along = slice(1 + offset, None if offset == 1 else -1 + offset)
    return (along, slice(None)) if axis == 0 else (slice(None), along)


def _pits(depth: np.ndarray, hit: np.ndarray, tolerance: np.ndarray) -> np.ndarray:
    """(H, W) pixels deeper than both neighbours on their row, or on their column, by more than
    `tolerance` (neighbours that missed do not count)."""
    pit = np.zeros_like(hit)
    for axis in (0, 1):
        here, before, after = _inner(axis, 0), _inner(axis, -1), _inner(axis, 1)
        deeper = depth[here] - np.maximum(depth[before], depth[after]) > tolerance[here]
        pit[here] |= deeper & hit[here] & hit[before] & hit[after]
    return pit


def _gaps(hit: np.ndarray) -> np.ndarray:
    """(H, W) misses between two hits on their row or on their column."""
    gap = np.zeros_like(hit)
    for axis in (0, 1):
        here, before, after = _inner(axis, 0), _inner(axis, -1), _inner(axis, 1)
        gap[here] |= ~hit[here] & hit[before] & hit[after]
    return gap


def suspicious_pixels(camera: Camera, valid: np.ndarray, values: np.ndarray, from_behind: np.ndarray) -> np.ndarray:
    """(H, W) pixels whose front or back ray may have slipped through an edge (module docstring)."""
    h, w = camera.height, camera.width
    n = h * w
    front, back = valid[:n].reshape(h, w), valid[n:].reshape(h, w)
    # float32 is ample against a tolerance of a pixel's footprint, and 3x faster than float64.
    z_front, z_back = (values[DEPTH, rows].astype(np.float32).reshape(h, w) for rows in (slice(0, n), slice(n, None)))
    tolerance = PIT_FOOTPRINTS * _footprint(camera, z_front)
    return ((front != back) | (front & back & (z_front > z_back))
            | from_behind[:n].reshape(h, w) | from_behind[n:].reshape(h, w)
            | _pits(z_front, front, tolerance) | _pits(-z_back, back, tolerance)
            | _gaps(front) | _gaps(back))


def _footprint(camera: Camera, depth: np.ndarray) -> np.ndarray:
    """The width of one pixel at `depth` along the optical axis: depth / fx, or 1 / fx (orthographic)."""
    # A Python float keeps a float32 depth float32 (numpy 2 promotion).
    return (np.abs(depth) if camera.model == "perspective" else np.ones_like(depth)) / float(camera.K[0, 0])


def _retrace(rs: RenderScene, camera: Camera, valid: np.ndarray, values: np.ndarray, pixels: np.ndarray) -> None:
    """Trace `pixels` (flat indices) again with the offset rays and keep, per side, the nearest
    front / farthest back hit among the original and the offset rays (in place)."""
    n, k = camera.height * camera.width, len(RETRACE_OFFSETS)
    # Lanes: for each side, for each pixel, the k offsets.
    pixel = np.tile(np.repeat(pixels, k), 2)
    back = np.repeat([False, True], len(pixels) * k)
    du, dv = (np.tile(RETRACE_OFFSETS[:, i], 2 * len(pixels)) for i in (0, 1))
    hit, found, _ = _trace(rs, camera, (pixel, back, du, dv))
    for side, sign in ((0, 1.0), (1, -1.0)):              # front: least depth; back: greatest
        rows = pixels + side * n
        lanes = slice(side * len(pixels) * k, (side + 1) * len(pixels) * k)
        candidate_hit = np.concatenate([valid[rows, None], hit[lanes].reshape(-1, k)], axis=1)
        candidate = np.concatenate([values[:, rows, None], found[:, lanes].reshape(CHANNELS, -1, k)], axis=2)
        key = np.where(candidate_hit, sign * candidate[DEPTH], np.inf)
        # The original ray keeps its hit unless an offset ray's is nearer (front) or farther
        # (back) by more than the offset itself can explain: then the original slipped.
        key[:, 0] -= KEEP_FOOTPRINTS * _footprint(camera, candidate[DEPTH, :, 0])
        best = np.argmin(key, axis=1)                       # ties keep the original ray (index 0)
        chosen = np.arange(len(pixels))
        valid[rows] = candidate_hit[chosen, best]
        values[:, rows] = candidate[:, chosen, best]


def trace_watertight(rs: RenderScene, camera: Camera) -> tuple[np.ndarray, np.ndarray, int]:
    """(valid (2N,), values (7, 2N), number of pixels traced again): the pixel-centre rays, with
    the suspicious pixels' results replaced by their re-traced ones."""
    valid, values, from_behind = _trace(rs, camera)
    pixels = np.flatnonzero(suspicious_pixels(camera, valid, values, from_behind))
    if len(pixels):
        _retrace(rs, camera, valid, values, pixels)
    return valid, values, len(pixels)


def maps_from(camera: Camera, valid: np.ndarray, values: np.ndarray) -> dict[str, np.ndarray]:
    """Mask and the six observation maps (schema layer names, (H, W, C)) from traced rays."""
    h, w = camera.height, camera.width
    n = h * w
    mask = valid[:n]
    # A pixel is in the observation set only where the front ray hit: clear the few back hits of
    # pixels whose front ray missed (indexing those alone is 30x cheaper than masking every row).
    values[:, n + np.flatnonzero(valid[n:] & ~mask)] = 0.0
    maps = {"mask": mask.astype(np.float32).reshape(h, w, 1)}
    for side, rows in (("front", slice(0, n)), ("back", slice(n, None))):
        # (C, N) -> (H, W, C): one pass over each map, channels gathered as it is written.
        for name, channels in (("albedo", slice(0, 3)), ("normal", slice(3, 6)), ("depth", slice(6, 7))):
            maps[f"{name}_{side}"] = np.ascontiguousarray(values[channels, rows].T).reshape(h, w, -1)
    return maps


def observe(rs: RenderScene, camera: Camera, timings: Timings | None = None) -> dict[str, np.ndarray]:
    """Mask and the six observation maps (schema layer names) for one camera, all (H, W, C)."""
    timings = timings or Timings()
    rs.set_camera(camera)
    if np.linalg.norm(camera.centre - rs.centre) <= rs.radius:
        raise ValueError("camera is inside the scan's bounding sphere; the inverted z-buffer needs it outside")
    return timings.measure("geometry_maps", lambda: maps_from(camera, *trace_watertight(rs, camera)[:2]))
