"""The canonical frame every scan is put in before rendering, and the scale checks.

Canonical frame (the one frame of the whole toolkit):

- right-handed, units are metres;
- +Y is up (from the feet to the head);
- the person faces +Z (the front of the body looks towards +Z), so the person's left
  hand is on the +X side (left = up x facing);
- the axis-aligned bounding box of the scan is centred at the origin, so the scan spans
  [-h/2, +h/2] along Y for a scan of height h (the feet are at y = -h/2, not at y = 0).

`canonicalise` maps a scan into this frame with a rotation about the source axes (a signed
permutation with determinant +1, so face winding is kept), one uniform scale and a
translation: canonical = s * R @ source + t. The 4x4 matrix [[s R, t], [0, 1]] is composed
onto `Scan.transform`, which therefore always maps points of the source file to the stored
vertices.

Scale: unit "auto" reads the height h of the scan along its up axis in file units and takes
0.3 <= h <= 3 as metres, 30 <= h <= 300 as centimetres and 300 < h <= 3000 as millimetres;
any other height is refused as an absurd scale. With an explicit unit ("m", "cm", "mm",
"in") the height after conversion must lie in [0.05, 5] m. `height_m` (the sidecar key, for
scans whose file unit is no unit at all, such as a head 8 units tall) replaces the unit: the
scale is height_m / h. A job-wide `target_height` then rescales uniformly so that the height
along Y is exactly that many metres, whatever the unit or height_m said.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from dataprep.inputs.scan import Scan, ScanError

AXES = {
    "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
}
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
# Heights (in file units) that "auto" accepts, each with the unit it implies.
AUTO_RANGES = ((0.3, 3.0, "m"), (30.0, 300.0, "cm"), (300.0, 3000.0, "mm"))
EXPLICIT_RANGE_M = (0.05, 5.0)


def axis_vector(name: str) -> np.ndarray:
    """'+x' ... '-z' -> unit vector; ValueError for anything else."""
    try:
        return np.array(AXES[name], dtype=np.float64)
    except (KeyError, TypeError):
        raise ValueError(f"axis must be one of {', '.join(AXES)}, not {name!r}") from None


def rotation_to_canonical(up: str, facing: str) -> np.ndarray:
    """3x3 rotation taking the source `up` axis to +Y and the source `facing` axis to +Z.

    Raises ValueError when the two axes are not perpendicular.
    """
    u, f = axis_vector(up), axis_vector(facing)
    if abs(float(u @ f)) > 0.5:
        raise ValueError(f"up {up} and facing {facing} must be perpendicular")
    # Rows are the source directions that become +X, +Y, +Z: the left side (up x facing,
    # which keeps the frame right-handed), up and facing.
    return np.stack([np.cross(u, f), u, f])


def _unit_scale(scan: Scan, height: float, unit: str) -> tuple[float, str]:
    """Metres per file unit for a scan `height` file units tall; ScanError when absurd."""
    if unit == "auto":
        for low, high, name in AUTO_RANGES:
            if low <= height <= high:
                return UNITS[name], name
        raise ScanError(scan.source, f"absurd scale: height along the up axis is {height:.6g} "
                                     "file units, which fits none of m (0.3-3), cm (30-300), "
                                     "mm (300-3000); set unit (m, cm, mm, in) or height_m (the scan's real height, "
                                     "for heads and busts) in scan.toml")
    if unit not in UNITS:
        raise ValueError(f"unit must be 'auto' or one of {', '.join(UNITS)}, not {unit!r}")
    metres = height * UNITS[unit]
    low, high = EXPLICIT_RANGE_M
    if not low <= metres <= high:
        raise ScanError(scan.source, f"absurd scale: height along the up axis is {height:.6g} {unit} "
                                     f"= {metres:.6g} m, outside [{low}, {high}] m")
    return UNITS[unit], unit


def canonicalise(scan: Scan, up: str = "+y", facing: str = "+z", unit: str = "auto",
                 target_height: float | None = None, height_m: float | None = None) -> Scan:
    """A new Scan in the canonical frame (see the module docstring); `scan` is not changed.

    `up` and `facing` name the source axes (in the frame of `scan.vertices`) that point
    from feet to head and out of the person's front.
    """
    try:
        rotation = rotation_to_canonical(up, facing)
    except ValueError as err:
        raise ScanError(scan.source, str(err)) from None
    if target_height is not None and not target_height > 0:
        raise ValueError(f"target_height must be positive, not {target_height!r}")
    if height_m is not None and unit != "auto":
        raise ValueError(f"give unit ({unit!r}) or height_m ({height_m!r}), not both")
    if height_m is not None and not height_m > 0:
        raise ValueError(f"height_m must be positive, not {height_m!r}")

    rotated = np.asarray(scan.vertices, dtype=np.float64) @ rotation.T
    low, high = rotated.min(axis=0), rotated.max(axis=0)
    height = float(high[1] - low[1])
    if height_m is not None:
        if not height > 0:
            raise ScanError(scan.source, "height along the up axis is 0: height_m cannot size it")
        scale, unit_used = height_m / height, f"height_m {height_m:g} (sidecar)"
    else:
        scale, unit_used = _unit_scale(scan, height, unit)
    if target_height is not None:
        scale = target_height / height
    translation = -scale * (low + high) / 2

    step = np.eye(4)
    step[:3, :3] = scale * rotation
    step[:3, 3] = translation
    vertices = rotated * scale + translation
    note = (f"canonical: up {up} facing {facing} -> +Y up, +Z facing; unit {unit_used}"
            f"{' (auto)' if unit == 'auto' and height_m is None else ''}, scale {scale:.6g}, "
            f"height {height * scale:.4g} m, bounding box centred at the origin")
    return replace(scan, vertices=vertices, transform=step @ scan.transform,
                   notes=[*scan.notes, note])
