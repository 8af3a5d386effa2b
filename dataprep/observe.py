"""Pixel-aligned geometry maps from our own rays through pixel centres.

Not from Mitsuba's ``aov`` integrator: its depth is the ray distance offset by the near clip and
its samples are averaged across silhouettes (DESIGN.md). One ray per pixel centre gives exact,
unfiltered surface samples, so a silhouette pixel is either fully surface or fully background.

Back maps come from the inverted z-buffer: for each pixel, a reversed ray on the same line,
starting beyond the scan's bounding sphere and travelling toward the camera, whose first hit
is therefore the farthest surface on that line. We never walk successive hits with
``spawn_ray``, which offsets along the normal and picks wrong triangles at grazing angles.

Speed (docs/performance.md): the front and the back rays of every pixel are one wavefront of
2 H W rays, generated, traced, shaded for albedo and mapped into the camera frame in one Dr.Jit
kernel; only the seven output channels come back to numpy. Ray set-up and the camera-frame
transform run in float64 (the ``Camera`` convention's arithmetic, as ``Camera.pixel_rays`` and
``Camera.world_to_camera`` do it), and every per-view value is an opaque JIT variable, so later
views reuse the compiled kernel.
"""
from __future__ import annotations

import numpy as np

from .cameras import Camera
from .scene import RenderScene
from .timing import Timings
from .variant import mitsuba

CHANNELS = 7  # per ray: albedo rgb, camera-frame normal xyz, depth


def _trace(rs: RenderScene, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(valid (2N,) bool, values (2N, 7) float64) for the front rays (lanes < N) then the back rays."""
    mi = mitsuba()
    import drjit as dr

    f64 = lambda value: dr.opaque(mi.Float64, float(value))  # noqa: E731 - no literal, no recompile
    h, w = camera.height, camera.width
    n = h * w
    R = [[f64(camera.cam_to_world[i, j]) for j in range(3)] for i in range(3)]
    C = [f64(c) for c in camera.cam_to_world[:3, 3]]
    fx, fy, cx, cy = (f64(camera.K[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))

    lane = dr.arange(mi.UInt32, 2 * n)
    back = lane >= n
    pixel = dr.select(back, lane - n, lane)
    u, v = mi.Float64(pixel % w), mi.Float64(pixel // w)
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
    dr.eval(valid, *channels)
    values = np.empty((2 * n, CHANNELS), np.float64)
    for k, channel in enumerate(channels):
        values[:, k] = np.asarray(channel)
    return np.asarray(valid, dtype=bool), values


def observe(rs: RenderScene, camera: Camera, timings: Timings | None = None) -> dict[str, np.ndarray]:
    """Mask and the six observation maps (schema layer names) for one camera, all (H, W, C)."""
    timings = timings or Timings()
    rs.set_camera(camera)
    if np.linalg.norm(camera.centre - rs.centre) <= rs.radius:
        raise ValueError("camera is inside the scan's bounding sphere; the inverted z-buffer needs it outside")
    valid, values = timings.measure("geometry_maps", _trace, rs, camera)
    h, w = camera.height, camera.width
    n = h * w
    mask = valid[:n]
    values[n:][~mask] = 0.0  # a pixel is in the observation set only where the front ray hit
    maps = {"mask": mask.astype(np.float32).reshape(h, w, 1)}
    for side, rows in (("front", values[:n]), ("back", values[n:])):
        maps[f"albedo_{side}"] = rows[:, 0:3].reshape(h, w, 3)
        maps[f"normal_{side}"] = rows[:, 3:6].reshape(h, w, 3)
        maps[f"depth_{side}"] = rows[:, 6:7].reshape(h, w, 1)
    return maps
