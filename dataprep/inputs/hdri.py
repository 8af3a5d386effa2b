"""HDRI environment maps: load, validate, and the one exposure rule.

Exposure rule (docs/format.md): HDRIs differ by orders of magnitude (the two Poly Haven maps in
../shared/assets peak at ~12 and ~3,600), so each map is scaled by
``normalisation = 1 / mean_luminance``, where mean_luminance is the solid-angle-weighted mean
Rec. 709 luminance of the equirectangular map over the whole sphere. A white diffuse convex
object under the normalised map then has an average radiance of about 1. A per-view exposure
``ev`` (stops) multiplies that by 2**ev; the metadata records both factors.

Memory: a map is read and checked in chunks of rows (`colour.rows_per_chunk`), so `check_environment` (what the
main process runs on every map before planning) holds a chunk, and `load_environment` the float32
map plus a chunk, never a float64 copy of it.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataprep.format.colour import rows_per_chunk
from dataprep.inputs.scan import ScanError, require_folder
from dataprep.variant import mitsuba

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
    require_folder(root, "folder of HDRIs", "--hdri")
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in HDRI_SUFFIXES and p.is_file())


def hdri_id(path: Path) -> str:
    return Path(path).stem.replace(".", "_")


def solid_angle_weights(h: int) -> np.ndarray:
    """Each row's solid angle, up to a constant: row i spans polar angle [pi i / H, pi (i + 1) / H],
    weighted by the sine at its centre."""
    return np.sin((np.arange(h) + 0.5) * np.pi / h)


def row_mean_luminance(rows: np.ndarray) -> np.ndarray:
    """Mean Rec. 709 luminance of each row of an (n, W, >=3) block, in float64. Row by row it is
    the same computation whatever the block, so a map read in chunks gets the same bits."""
    return (rows[..., :3].astype(np.float64) @ REC709_LUMINANCE).mean(axis=1)


def solid_angle_mean_luminance(radiance: np.ndarray) -> float:
    """Mean luminance over the sphere of an equirectangular map (see `solid_angle_weights`),
    computed a chunk of rows at a time (no full-image float64 temporary)."""
    h, step = radiance.shape[0], rows_per_chunk(radiance.shape[1])
    means = np.concatenate([row_mean_luminance(radiance[top:top + step]) for top in range(0, h, step)])
    weights = solid_angle_weights(h)
    return float((means * weights).sum() / weights.sum())


class _Scan:
    """Finiteness, sign and row luminance of a map seen chunk by chunk."""

    def __init__(self, path: Path):
        self.path, self.bad, self.negative, self.means = path, 0, None, []

    def add(self, rows: np.ndarray) -> None:
        finite = np.isfinite(rows)
        if not finite.all():
            self.bad += int(finite.size - np.count_nonzero(finite))
            return
        low = float(rows.min()) if rows.size else 0.0
        if low < 0:
            self.negative = low if self.negative is None else min(self.negative, low)
        if not self.bad and self.negative is None:
            self.means.append(row_mean_luminance(rows))

    def mean_luminance(self, h: int) -> float:
        if self.bad:
            raise ScanError(self.path, f"HDRI has {self.bad} NaN or infinite values")
        if self.negative is not None:
            raise ScanError(self.path, f"HDRI has negative radiance (min {self.negative:.3g})")
        weights = solid_angle_weights(h)
        mean = float((np.concatenate(self.means) * weights).sum() / weights.sum())
        if not mean > 0:
            raise ScanError(self.path, "HDRI is black (mean luminance 0)")
        return mean


def _check_shape(path: Path, h: int, w: int) -> None:
    if h < 2 or w < 4:
        raise ScanError(path, f"HDRI has shape ({h}, {w}, 3), expected an (H, W, 3) image")
    if abs(w - 2 * h) > 1:
        raise ScanError(path, f"HDRI is {w}x{h}; an equirectangular map is twice as wide as it is high")


def _exr_layout(path: Path) -> tuple[int, int, int, list[str]]:
    """(first row, height, width, the channel names to read as R, G, B) of an EXR's header."""
    import OpenEXR

    with OpenEXR.File(str(path), header_only=True) as exr:
        header = dict(exr.header())     # the File's own dict is emptied when it closes
    names = sorted(getattr(channel, "name", channel) for channel in header["channels"])
    (x0, y0), (x1, y1) = header["dataWindow"]
    for prefix in ("", *sorted({n.rsplit(".", 1)[0] + "." for n in names if "." in n})):
        rgb = [f"{prefix}{c}" for c in "RGB"]
        if all(n in names for n in rgb):
            return int(y0), int(y1) - int(y0) + 1, int(x1) - int(x0) + 1, rgb
        if f"{prefix}Y" in names:  # a luminance-only map
            return int(y0), int(y1) - int(y0) + 1, int(x1) - int(x0) + 1, [f"{prefix}Y"] * 3
    raise ScanError(path, f"HDRI has no R, G, B (or Y) channels (has {names[:6]})")


def _exr_chunks(path: Path):
    """(height, width, iterator of (first row, (n, W, 3) float32 rows)) of an EXR, read a chunk
    of scanlines at a time as float32 (half and uint channels converted by OpenEXR).

    With OpenEXR's InputFile, the one reader of the package that reads a range of scanlines:
    File() decodes every channel of the whole image at once (measured: 1.7 GB for a 16384x8192
    float32 RGB map, 5.9 GB with the stack and checks that followed; streamed, the check takes
    0.15 GB). Not with mi.Bitmap: measured on Mitsuba 3.9.1, its EXR reader deadlocks when Dr.Jit
    runs with one thread (our pool's workers do), and it cannot read HTJ2K-compressed files."""
    import Imath
    import OpenEXR

    first, h, w, names = _exr_layout(path)
    unique = list(dict.fromkeys(names))
    pixel = Imath.PixelType(Imath.PixelType.FLOAT)

    def whole_file_chunks():
        # OpenEXR without the deprecated InputFile: one read of every channel, handed out in chunks.
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            planes = {name: np.asarray(exr.channels()[name].pixels) for name in unique}
        step = rows_per_chunk(w)
        for top in range(0, h, step):
            yield top, np.stack([planes[name][top:top + step] for name in names], axis=-1).astype(np.float32)

    def chunks():
        exr = OpenEXR.InputFile(str(path))
        try:
            step = rows_per_chunk(w)
            for top in range(0, h, step):
                n = min(step, h - top)
                planes = dict(zip(unique, exr.channels(unique, pixel, first + top, first + top + n - 1)))
                rows = np.empty((n, w, 3), np.float32)
                for c, name in enumerate(names):
                    rows[..., c] = np.frombuffer(planes[name], np.float32).reshape(n, w)
                yield top, rows
        finally:
            exr.close()

    return h, w, (chunks() if hasattr(OpenEXR, "InputFile") else whole_file_chunks())


def _read_with_mitsuba(path: Path) -> np.ndarray:
    mi = mitsuba()
    bitmap = mi.Bitmap(str(path)).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False)
    return np.array(bitmap, dtype=np.float32)


def _chunks(path: Path):
    """(height, width, iterator of (first row, float32 rows)) of an .exr (streamed) or .hdr (read
    whole by Mitsuba, then handed out in chunks)."""
    if path.suffix.lower() == ".exr":
        return _exr_chunks(path)
    radiance = _read_with_mitsuba(path)
    if radiance.ndim != 3 or radiance.shape[2] < 3:
        raise ScanError(path, f"HDRI has shape {radiance.shape}, expected an (H, W, 3) image")
    h, w = radiance.shape[:2]
    step = rows_per_chunk(w)
    return h, w, ((top, radiance[top:top + step, :, :3]) for top in range(0, h, step))


def _read(path: Path, keep: bool) -> tuple[np.ndarray | None, float]:
    """(the (H, W, 3) float32 map if `keep`, its mean luminance), checked chunk by chunk: memory
    is the map (when kept) plus a chunk."""
    path = Path(path)
    if path.is_dir():
        found = sorted(p.name for p in path.iterdir() if p.suffix.lower() in HDRI_SUFFIXES)
        raise ScanError(path, "is a folder, not an HDRI file: name one .exr or .hdr file"
                              + (f" (it holds {', '.join(found[:4])}{' ...' if len(found) > 4 else ''})" if found else ""))
    if not path.is_file():
        raise ScanError(path, "HDRI file does not exist")
    if path.suffix.lower() not in HDRI_SUFFIXES:
        raise ScanError(path, f"HDRI must be one of {HDRI_SUFFIXES}")
    try:
        h, w, chunks = _chunks(path)
        _check_shape(path, h, w)
        radiance = np.empty((h, w, 3), np.float32) if keep else None
        seen = _Scan(path)
        for top, rows in chunks:
            seen.add(rows)
            if radiance is not None:
                radiance[top:top + len(rows)] = rows
    except ScanError:
        raise
    except Exception as error:  # OpenEXR and Mitsuba raise RuntimeError/OSError with their own wording
        raise ScanError(path, f"unreadable HDRI ({str(error).strip().splitlines()[-1][:200]})") from error
    return radiance, seen.mean_luminance(h)


def check_environment(path: Path) -> float:
    """Validate an .exr or .hdr map as `load_environment` does without keeping its pixels (an
    EXR is streamed: memory is a chunk of rows); its mean luminance. ScanError names the file."""
    return _read(path, keep=False)[1]


def load_environment(path: Path) -> Environment:
    """Read an .exr or .hdr equirectangular map; ScanError names the file and what is wrong."""
    radiance, mean = _read(path, keep=True)
    return Environment(hdri_id(path), Path(path), radiance, mean)
