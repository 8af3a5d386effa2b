"""Pixel-aligned geometry maps from our own rays through pixel centres.

Not from Mitsuba's ``aov`` integrator: its depth is the ray distance offset by the near clip and
its samples are averaged across silhouettes (DESIGN.md). One ray per pixel centre gives exact,
unfiltered surface samples, so a silhouette pixel is either fully surface or fully background.

Back maps come from the inverted z-buffer: for each pixel, a reversed ray on the same line,
starting beyond the scan's bounding sphere and travelling toward the camera, whose first hit
is therefore the farthest surface on that line. We never walk successive hits with
``spawn_ray``, which offsets along the normal and picks wrong triangles at grazing angles.
"""
from __future__ import annotations

import numpy as np

from .cameras import Camera
from .scene import RenderScene
from .timing import Timings
from .variant import mitsuba


def _intersect(rs: RenderScene, origins: np.ndarray, directions: np.ndarray, maxt: np.ndarray | float):
    """First hits of many rays -> (valid, position, shading normal, albedo), numpy, world frame."""
    mi = mitsuba()
    import drjit as dr

    ray = mi.Ray3f(mi.Point3f(*(mi.Float(c) for c in origins.T.astype(np.float32))),
                   mi.Vector3f(*(mi.Float(c) for c in directions.T.astype(np.float32))))
    ray.maxt = mi.Float(np.broadcast_to(np.float32(maxt), len(origins)).copy())
    si = rs.mi_scene.ray_intersect(ray)
    albedo = si.bsdf().eval_diffuse_reflectance(si, si.is_valid())
    dr.eval(si.p, si.sh_frame.n, albedo)
    valid = np.array(si.is_valid(), dtype=bool)
    # Positions re-derived from the ray and the hit distance in float64: the float32 si.p of a
    # far-away back ray carries that ray's large origin's rounding error.
    t = np.array(si.t, dtype=np.float64)
    position = origins + directions * np.where(valid, t, 0.0)[:, None]
    normal = np.stack([np.array(c) for c in si.sh_frame.n], axis=1).astype(np.float64)
    colour = np.stack([np.array(c) for c in albedo], axis=1).astype(np.float64)
    return valid, position, normal, colour


def observe(rs: RenderScene, camera: Camera, timings: Timings | None = None) -> dict[str, np.ndarray]:
    """Mask and the six observation maps (schema layer names) for one camera, all (H, W, C)."""
    timings = timings or Timings()
    rs.set_camera(camera)
    h, w = camera.height, camera.width
    origins, directions = camera.pixel_rays()
    if np.linalg.norm(camera.centre - rs.centre) <= rs.radius:
        raise ValueError("camera is inside the scan's bounding sphere; the inverted z-buffer needs it outside")

    front = timings.measure("front_maps", _intersect, rs, origins, directions, np.inf)
    # Start each back ray beyond the bounding sphere on the same line, pointing back at the camera.
    far = np.linalg.norm(origins - rs.centre, axis=1) + rs.radius * 1.01 + 1e-3
    back = timings.measure("back_maps", _intersect, rs, origins + directions * far[:, None], -directions, far)

    mask = front[0]
    rotation = camera.cam_to_world[:3, :3]
    maps = {"mask": mask.astype(np.float32).reshape(h, w, 1)}
    for side, (valid, position, normal, colour) in (("front", front), ("back", back)):
        valid = valid & mask  # a pixel is in the observation set only where the front ray hit
        depth = camera.world_to_camera(position)[:, 2]
        n_cam = normal @ rotation  # world -> camera frame (rotation only)
        n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-12)
        maps[f"albedo_{side}"] = np.where(valid[:, None], np.clip(colour, 0, 1), 0).reshape(h, w, 3)
        maps[f"normal_{side}"] = np.where(valid[:, None], n_cam, 0).reshape(h, w, 3)
        maps[f"depth_{side}"] = np.where(valid, depth, 0).reshape(h, w, 1)
    return maps
