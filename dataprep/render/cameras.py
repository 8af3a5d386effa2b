"""Camera models and the one camera convention used everywhere (numpy only, no mitsuba).

Convention (docs/format.md quotes this):
- Camera frame is OpenCV's: +x right, +y down, +z forward (the viewing direction).
- ``cam_to_world`` (4x4) maps camera-frame points to world points; its last column is the
  camera centre (perspective) or the centre of the image plane (orthographic).
- Pixel (column j, row i) has its centre at pixel coordinates (u, v) = (j, i); the image spans
  [-0.5, W - 0.5] x [-0.5, H - 0.5]; row 0 is the top of the image.
- Perspective ``K`` = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels (OpenCV): a camera-frame
  point (x, y, z) projects to u = fx x / z + cx, v = fy y / z + cy.
- Orthographic ``K`` has the same layout with fx, fy in pixels per scene unit and no division:
  u = fx x + cx, v = fy y + cy; every pixel's ray is parallel to +z and starts on the z = 0
  plane of the camera frame.
- Depth is the camera-frame z of a point (distance along the optical axis, not along the ray).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MODELS = ("perspective", "orthographic")


@dataclass(frozen=True)
class Camera:
    model: str                 # "perspective" or "orthographic"
    width: int                 # pixels
    height: int                # pixels
    K: np.ndarray              # (3, 3), see module docstring
    cam_to_world: np.ndarray   # (4, 4), OpenCV camera frame -> world

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"camera model {self.model!r} is not one of {MODELS}")

    @property
    def centre(self) -> np.ndarray:
        return self.cam_to_world[:3, 3]

    @property
    def forward(self) -> np.ndarray:
        return self.cam_to_world[:3, 2]

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) pixel-centre coordinates, each (H, W), row-major."""
        v, u = np.meshgrid(np.arange(self.height, dtype=np.float64),
                           np.arange(self.width, dtype=np.float64), indexing="ij")
        return u, v

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space ray origins and unit directions through every pixel centre, (H*W, 3) each."""
        u, v = (a.ravel() for a in self.pixel_grid())
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        R, t = self.cam_to_world[:3, :3], self.cam_to_world[:3, 3]
        if self.model == "perspective":
            d_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=1)
            d = d_cam @ R.T
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o = np.broadcast_to(t, d.shape).copy()
        else:
            o_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.zeros_like(u)], axis=1)
            o = o_cam @ R.T + t
            d = np.broadcast_to(R[:, 2], o.shape).copy()
        return o, d

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        R, t = self.cam_to_world[:3, :3], self.cam_to_world[:3, 3]
        return (np.asarray(points) - t) @ R

    def camera_to_world(self, points: np.ndarray) -> np.ndarray:
        R, t = self.cam_to_world[:3, :3], self.cam_to_world[:3, 3]
        return np.asarray(points) @ R.T + t

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> pixel coordinates (N, 2) in the convention above."""
        p = self.world_to_camera(points_world)
        if self.model == "perspective":
            p = p[:, :2] / p[:, 2:3]
        else:
            p = p[:, :2]
        return p * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]

    def unproject_depth(self, depth: np.ndarray) -> np.ndarray:
        """A depth map (H, W) of camera-frame z -> world points (H*W, 3) (invalid pixels included)."""
        u, v = (a.ravel() for a in self.pixel_grid())
        z = np.asarray(depth, np.float64).ravel()
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        if self.model == "perspective":
            p = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
        else:
            p = np.stack([(u - cx) / fx, (v - cy) / fy, z], axis=1)
        return self.camera_to_world(p)

    def to_json(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height,
                "K": self.K.tolist(), "cam_to_world": self.cam_to_world.tolist(),
                "frame": "opencv: x right, y down, z forward; pixel centres at integer (u, v)"}

    @classmethod
    def from_json(cls, d: dict) -> "Camera":
        return cls(d["model"], int(d["width"]), int(d["height"]), np.array(d["K"], float),
                   np.array(d["cam_to_world"], float))


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """cam_to_world (OpenCV frame) for a camera at ``eye`` looking at ``target``, ``up`` up in the image."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # points down in the image
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def orbit_pose(yaw_deg: float, pitch_deg: float, distance: float, target=(0.0, 0.0, 0.0),
               roll_deg: float = 0.0) -> np.ndarray:
    """Camera on a sphere around ``target``: yaw 0 looks at the person's front (camera on +Z),
    positive yaw moves the camera counter-clockwise seen from above (+Y), positive pitch raises it."""
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    offset = distance * np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    pose = look_at(np.asarray(target, float) + offset, target)
    if roll_deg:
        c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
        pose[:3, :3] = pose[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return pose


def intrinsics(width: int, height: int, fx: float, fy: float | None = None) -> np.ndarray:
    """K with the principal point at the image centre ((W-1)/2, (H-1)/2 in pixel-centre coordinates)."""
    return np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx if fy is None else fy, (height - 1) / 2],
                     [0.0, 0.0, 1.0]])


def perspective(width: int, height: int, fov_x_deg: float, cam_to_world: np.ndarray) -> Camera:
    """A pinhole camera whose horizontal field of view (edge to edge of the image) is ``fov_x_deg``."""
    fx = (width / 2) / np.tan(np.radians(fov_x_deg) / 2)
    return Camera("perspective", width, height, intrinsics(width, height, fx), cam_to_world)


def orthographic(width: int, height: int, extent_x: float, cam_to_world: np.ndarray) -> Camera:
    """An orthographic camera whose image is ``extent_x`` scene units wide (edge to edge)."""
    return Camera("orthographic", width, height, intrinsics(width, height, width / extent_x), cam_to_world)


def framing_distance(radius: float, fov_x_deg: float, aspect_hw: float = 1.0, margin: float = 1.05) -> float:
    """Distance at which a sphere of ``radius`` fits in the narrower field of view, with ``margin``."""
    half = np.radians(fov_x_deg) / 2
    half_narrow = min(half, np.arctan(np.tan(half) * aspect_hw))
    return margin * radius / np.sin(half_narrow)


def framed_camera(model: str, size: int, centre, radius: float, *, yaw_deg: float, pitch_deg: float = 0.0,
                  roll_deg: float = 0.0, fov_deg: float = 30.0, margin: float = 1.05) -> Camera:
    """A square camera orbiting ``centre`` whose image just holds the sphere of ``radius`` x margin."""
    if model == "orthographic":
        # Any distance outside the sphere gives the same image; 3 radii keeps depths readable.
        pose = orbit_pose(yaw_deg, pitch_deg, 3.0 * radius, target=centre, roll_deg=roll_deg)
        return orthographic(size, size, 2 * radius * margin, pose)
    pose = orbit_pose(yaw_deg, pitch_deg, framing_distance(radius, fov_deg, margin=margin), target=centre,
                      roll_deg=roll_deg)
    return perspective(size, size, fov_deg, pose)
