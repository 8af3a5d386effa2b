"""HDRI environment maps: load, validate, and the one exposure rule.

Exposure rule (docs/format.md): HDRIs differ by orders of magnitude (the two Poly Haven maps in
../shared/assets peak at ~12 and ~3,600), so each map is scaled by
``normalisation = 1 / mean_luminance``, where mean_luminance is the solid-angle-weighted mean
Rec. 709 luminance of the equirectangular map over the whole sphere. A white diffuse convex
object under the normalised map then has an average radiance of about 1. A per-view exposure
``ev`` (stops) multiplies that by 2**ev; the metadata records both factors.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scan import ScanError
from .variant import mitsuba

HDRI_SUFFIXES = (".exr", ".hdr")
REC709_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


@dataclass
class Environment:
    hdri_id: str
    source: Path
    radiance: np.ndarray    # (H, W, 3) float32 linear, equirectangular, top row = straight up
    mean_luminance: float   # solid-angle weighted, before normalisation

    @property
    def normalisation(self) -> float:
        return 1.0 / self.mean_luminance

    def scale_for(self, ev: float) -> float:
        return self.normalisation * 2.0 ** ev


def discover_hdris(root: Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise ScanError(root, "HDRI folder does not exist")
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in HDRI_SUFFIXES and p.is_file())


def hdri_id(path: Path) -> str:
    return Path(path).stem.replace(".", "_")


def solid_angle_mean_luminance(radiance: np.ndarray) -> float:
    """Mean luminance over the sphere of an equirectangular map (row i spans polar angle
    [pi i / H, pi (i + 1) / H]; each row's solid angle is proportional to the sine at its centre)."""
    h = radiance.shape[0]
    weights = np.sin((np.arange(h) + 0.5) * np.pi / h)
    luminance = radiance[..., :3].astype(np.float64) @ REC709_LUMINANCE
    return float((luminance.mean(axis=1) * weights).sum() / weights.sum())


def _read_exr(path: Path) -> np.ndarray:
    """RGB of an EXR with the OpenEXR package. Not with mi.Bitmap: measured on Mitsuba 3.9.1, its
    EXR reader deadlocks when Dr.Jit runs with one thread (our pool's workers do), and it cannot
    read HTJ2K-compressed files."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as exr:
        channels = {name: np.asarray(ch.pixels) for name, ch in exr.channels().items()}
    for prefix in ("", *sorted({n.rsplit(".", 1)[0] + "." for n in channels if "." in n})):
        names = [f"{prefix}{c}" for c in "RGB"]
        if all(n in channels for n in names):
            return np.stack([channels[n].astype(np.float32) for n in names], axis=-1)
        if f"{prefix}Y" in channels:  # a luminance-only map
            return np.repeat(channels[f"{prefix}Y"].astype(np.float32)[..., None], 3, axis=-1)
    raise ScanError(path, f"HDRI has no R, G, B (or Y) channels (has {sorted(channels)[:6]})")


def _read_with_mitsuba(path: Path) -> np.ndarray:
    mi = mitsuba()
    bitmap = mi.Bitmap(str(path)).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False)
    return np.array(bitmap, dtype=np.float32)


def load_environment(path: Path) -> Environment:
    """Read an .exr or .hdr equirectangular map; ScanError names the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(path, "HDRI file does not exist")
    if path.suffix.lower() not in HDRI_SUFFIXES:
        raise ScanError(path, f"HDRI must be one of {HDRI_SUFFIXES}")
    try:
        radiance = _read_exr(path) if path.suffix.lower() == ".exr" else _read_with_mitsuba(path)
    except ScanError:
        raise
    except Exception as error:  # OpenEXR and Mitsuba raise RuntimeError/OSError with their own wording
        raise ScanError(path, f"unreadable HDRI ({str(error).strip().splitlines()[-1][:200]})") from error
    if radiance.ndim != 3 or radiance.shape[0] < 2 or radiance.shape[1] < 4:
        raise ScanError(path, f"HDRI has shape {radiance.shape}, expected an (H, W, 3) image")
    h, w = radiance.shape[:2]
    if abs(w - 2 * h) > 1:
        raise ScanError(path, f"HDRI is {w}x{h}; an equirectangular map is twice as wide as it is high")
    if not np.isfinite(radiance).all():
        raise ScanError(path, f"HDRI has {int((~np.isfinite(radiance)).sum())} NaN or infinite values")
    if (radiance < 0).any():
        raise ScanError(path, f"HDRI has negative radiance (min {radiance.min():.3g})")
    mean = solid_angle_mean_luminance(radiance)
    if not mean > 0:
        raise ScanError(path, "HDRI is black (mean luminance 0)")
    return Environment(hdri_id(path), path, radiance, mean)
