"""The in-memory scan every later stage works on, and the one error type for bad input.

UV convention (one place): ``uv`` follows OBJ/trimesh, v = 0 at the *bottom* row of the
texture image; ``texture`` is stored top row first (as PIL and every image file store it).
The Mitsuba scene builder converts to Mitsuba's internal convention (v = 0 at the top).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np


class ScanError(ValueError):
    """A scan (or HDRI) that cannot be used: the message names the file and the reason."""

    def __init__(self, path: Path | str, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):
        # Pickled with both arguments: a scan known bad at discovery travels to worker processes
        # inside its ScanSource, and the default (the message alone) cannot be unpickled there,
        # which broke the whole process pool (found by experiments/fault_injection.py).
        return type(self), (self.path, self.reason)


def require_folder(path: Path, what: str, option: str) -> None:
    """ScanError unless ``path`` is a folder, saying what was found instead: nothing, or a file
    (and the folder that holds it)."""
    path = Path(path)
    if path.is_dir():
        return
    if path.exists():
        raise ScanError(path, f"is a file, not a {what}: {option} takes a folder (this file is in {path.parent})")
    raise ScanError(path, f"{what} does not exist")


@dataclass
class Scan:
    """A triangle mesh with albedo, in the frame given by ``transform``."""

    scan_id: str
    source: Path                              # the mesh file it was loaded from
    vertices: np.ndarray                      # (V, 3) float64, scene units
    faces: np.ndarray                         # (F, 3) int64, counter-clockwise seen from outside
    uv: np.ndarray | None = None              # (V, 2) float64, v = 0 at the texture's bottom row
    texture: np.ndarray | None = None         # (H, W, 3) float32 linear albedo in [0, 1], top row first
    vertex_colors: np.ndarray | None = None   # (V, 3) float32 linear albedo in [0, 1]
    texture_source: Path | None = None        # the image file the texture came from, if any
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))  # source file -> these vertices
    notes: list[str] = field(default_factory=list)  # what loading and cleaning did, for the metadata

    def with_geometry(self, vertices: np.ndarray, faces: np.ndarray, uv=None, vertex_colors=None) -> "Scan":
        return replace(self, vertices=vertices, faces=faces, uv=uv, vertex_colors=vertex_colors)

    @property
    def has_albedo(self) -> bool:
        return (self.uv is not None and self.texture is not None) or self.vertex_colors is not None
