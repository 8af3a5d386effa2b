"""The point arrays of one example's ``.npz`` (the paper's deterministic 3D losses), declared once
for the writer (dataprep.render.points), the verifier and the loader, as the schema declares the
EXR layers."""
from __future__ import annotations

from typing import NamedTuple


class PointArray(NamedTuple):
    name: str
    dtype: str
    shape: tuple            # ("Ns", 3): Ns rows of 3; ("Nn",): Nn values. Ns / Nn: the counts below
    meaning: str

    @property
    def shape_text(self) -> str:
        """As docs/format.md writes it: "(Ns, 3)", "(Nn,)"."""
        return "(" + ", ".join(map(str, self.shape)) + ("," if len(self.shape) == 1 else "") + ")"


# Ns = surface count, Nn = near count = len(sigmas_m) * near_per_sigma + uniform, ordered by kind
# (sigma 0 first, uniform points last). Positions and normals are in the example's camera frame (OpenCV).
POINT_ARRAYS: tuple[PointArray, ...] = (
    PointArray("surface_xyz", "float32", ("Ns", 3),
               "points on the scan surface (area-weighted faces, uniform barycentrics), camera frame, metres; SDF = 0"),
    PointArray("surface_normal", "float32", ("Ns", 3),
               "unit outward shading normal there (interpolated vertex normals, as rendered), camera frame"),
    PointArray("surface_albedo", "float32", ("Ns", 3),
               "linear RGB albedo in [0, 1] there (bilinear texture at the interpolated UV, or vertex colours)"),
    PointArray("near_xyz", "float32", ("Nn", 3),
               "surface points plus isotropic Gaussian offsets (one batch per sigma), then points uniform in the "
               "padded bounding box, camera frame, metres"),
    PointArray("near_inside", "uint8", ("Nn",),
               "1 where the point is inside the scan (generalised winding number > 0.5), else 0"),
    PointArray("near_albedo", "float32", ("Nn", 3),
               "linear RGB albedo in [0, 1] of the nearest point of the scan surface"),
    PointArray("near_kind", "uint8", ("Nn",),
               "how the point was made: k = index into sigmas_m for Gaussian offsets, len(sigmas_m) for uniform points"),
)
