"""Denoise the shaded RGB with Intel Open Image Denoise (OIDN), the example's own albedo and normals as its guides.

How the guides are prepared, and why (measured in benchmarks/denoise.py, docs/performance.md
"Render: denoising the RGB"): OIDN wants auxiliary images filtered like the colour. Our RGB is
box-filtered over each pixel's area and premultiplied by alpha (the covered fraction,
dataprep.render.shade), while the albedo and normal maps hold one ray through the pixel centre. So each
guide is premultiplied by the RGB's own alpha, and the pixels the surface only grazes (alpha > 0,
no hit at the centre) take the nearest hit pixel's albedo and normal. OIDN then prefilters the
guides itself (``cleanAux`` off): on the bundled scans that was closer to the reference than
telling it they are clean (which also runs a 2.3x slower network at quality "high"), as close as
albedo and normal AOVs rendered by Mitsuba from extra samples, and it costs no extra rays.

OIDN filters only the box around the covered pixels, plus a margin, on a fixed grid of the frame
(``covered_box``): outside it the colour and the guides are 0, and so is the output.

Alpha is never denoised: the output keeps the render's A bit for bit, and RGB is 0 wherever
A is 0 (premultiplied colour cannot exceed its coverage; OIDN would bleed light into the
background) and never negative.

Determinism: one OIDN CPU device per thread count, no thread affinity (a render worker shares the
cores with Mitsuba's own threads). The same inputs, quality and thread count give the same bytes
(tests/dataprep/render/test_denoise.py); on this machine 1 and 2 threads gave the same bytes too (benchmarks/denoise.py
reports it), which OIDN does not promise across thread counts or CPU instruction sets.
"""
from __future__ import annotations

import functools
import importlib.util
from dataclasses import dataclass

import numpy as np

DENOISERS = ("none", "oidn")
QUALITIES = ("high", "balanced", "fast")


# Below this image size OIDN has too little context to trust: on a flat, noise-free, fully
# covered image (colour 0.5, albedo 0.5) its output away from the frame's border was 0.498-0.502 at
# 32 px, 0.495-0.510 at 16, 0.477-0.537 at 8, 0.37-0.67 at 3 and 0.03 at 1 px (OIDN 2.5.1).
MIN_RESOLUTION = 32


@dataclass(frozen=True)
class DenoiseSettings:
    """How the shaded RGB is denoised (the job's ``[render]`` keys of the same names; their
    defaults are these)."""

    denoise: str = "none"         # "none" or "oidn"
    quality: str = "high"         # OIDN's filter quality: "high", "balanced" or "fast"
    keep_noisy: bool = False      # also write the raw RGB as the layer rgb_noisy

    @classmethod
    def chosen(cls, denoise: str, quality: str, keep_noisy: bool) -> "DenoiseSettings | None":
        """The settings a job or a view asks for; None for no denoiser."""
        return None if denoise == "none" else cls(denoise, quality, keep_noisy)


def check_request(denoise: str, quality: str, keep_noisy: bool) -> None:
    """ValueError for settings that contradict each other (a job's ``[render]`` keys, or the
    flags of ``dataprep view``): without a denoiser there is no raw RGB to keep and no quality to
    choose."""
    if denoise == "none" and keep_noisy:
        raise ValueError('keep_noisy (--keep-noisy) needs denoise = "oidn" (without a denoiser the RGB is the raw one)')
    if denoise == "none" and quality != DenoiseSettings.quality:
        raise ValueError(f'denoise_quality = "{quality}" (--denoise-quality) needs denoise = "oidn"')


def check_resolution(denoise: str, resolution: int) -> None:
    """ValueError where a denoiser is asked for images smaller than ``MIN_RESOLUTION``."""
    if denoise != "none" and resolution < MIN_RESOLUTION:
        raise ValueError(f'denoise = "{denoise}" needs images of at least {MIN_RESOLUTION} px (OIDN has too little '
                         f"context below that), got {resolution}")


def check_available(denoise: str) -> None:
    """ValueError unless the denoiser ``denoise`` names can run here (checked when a job or a
    ``dataprep view`` starts, before anything renders)."""
    if denoise == "oidn" and importlib.util.find_spec("pyoidn") is None:
        raise ValueError('[render] denoise = "oidn" needs the pyoidn package (Intel Open Image Denoise), which is not '
                         "installed: its wheels exist for x86-64 only (Linux, Windows, Intel macOS), so pyproject.toml "
                         "installs it there; elsewhere build OIDN's Python binding yourself or use denoise = \"none\"")


def oidn_version() -> str:
    import pyoidn
    return pyoidn.version.oidn_version


@functools.cache  # one committed device (and filter) per thread count, for the life of the process
def _filter(threads: int):
    import pyoidn

    device = pyoidn.Device(pyoidn.OIDN_DEVICE_TYPE_CPU)
    device.set_int("numThreads", int(threads))
    device.set_bool("setAffinity", False)
    device.commit()
    _raise_on_error(device, "device creation")
    return device, pyoidn.Filter(device, pyoidn.OIDN_FILTER_TYPE_RT)


def _raise_on_error(device, what: str) -> None:
    message = device.get_error()
    if message:
        raise RuntimeError(f"OIDN {what} failed: {message}")


def guides_from_maps(alpha: np.ndarray, mask: np.ndarray, albedo: np.ndarray,
                     normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(albedo, normal) guide images (H, W, 3) float32, filtered like the colour (module docstring).

    ``alpha`` (H, W) is the RGB's covered fraction, ``mask`` (H, W) the pixel-centre hit mask,
    ``albedo`` and ``normal`` (H, W, 3) the pixel-centre front maps (0 where the mask is 0)."""
    alpha = np.asarray(alpha, np.float32)
    hit = np.asarray(mask) > 0
    grazed = (alpha > 0) & ~hit
    albedo = np.array(albedo, np.float32)
    normal = np.array(normal, np.float32)
    if grazed.any() and hit.any():
        from scipy import ndimage  # here, not at import: it took ~0.14 s of every dataprep command's start

        # The nearest hit pixel (Euclidean, ties broken by scipy's fixed scan order).
        _, (rows, cols) = ndimage.distance_transform_edt(~hit, return_indices=True)
        albedo[grazed] = albedo[rows[grazed], cols[grazed]]
        normal[grazed] = normal[rows[grazed], cols[grazed]]
    coverage = alpha[..., None]
    return albedo * coverage, normal * coverage


# OIDN's cost grows with the pixels it filters, and outside the covered region its inputs and our
# output are all 0, so it filters only the covered box, widened by CROP_MARGIN px and snapped
# outward to a CROP_GRID-px grid of the frame. The grid matters: OIDN's network pools by 2 several
# times, and a box off the grid shifts the pooling (measured at 24 spp, 512x512, on the bundled
# scans: off the grid the output moved by 1e-3 relMSE from the full frame's, on it by 3e-6 at this
# margin, 0.05% of its error against a 4096-spp reference). The box took 41-72% of a frame and
# cut the filter's time in about that ratio (benchmarks/denoise.py, docs/performance.md).
CROP_MARGIN = 16
CROP_GRID = 16


def covered_box(alpha: np.ndarray) -> tuple[slice, slice] | None:
    """The (rows, columns) OIDN filters: pixels with ``alpha`` > 0, widened and snapped as above;
    None where nothing is covered."""
    rows = np.flatnonzero((alpha > 0).any(axis=1))
    if not len(rows):
        return None
    cols = np.flatnonzero((alpha > 0).any(axis=0))
    h, w = alpha.shape

    def span(first: int, last: int, size: int) -> slice:
        start = max(first - CROP_MARGIN, 0) // CROP_GRID * CROP_GRID
        stop = -(-(last + 1 + CROP_MARGIN) // CROP_GRID) * CROP_GRID
        return slice(start, min(stop, size))

    return span(rows[0], rows[-1], h), span(cols[0], cols[-1], w)


def denoise_rgba(rgba: np.ndarray, albedo: np.ndarray, normal: np.ndarray, *, quality: str = "high",
                 threads: int = 1) -> np.ndarray:
    """(H, W, 4) premultiplied linear RGBA -> the same with RGB denoised by OIDN's HDR filter.

    ``albedo`` and ``normal`` are the guides of ``guides_from_maps`` (OIDN prefilters them); A is
    returned unchanged. Only ``covered_box`` is filtered; the RGB is 0 outside it."""
    if quality not in QUALITIES:
        raise ValueError(f"OIDN quality {quality!r} is not one of {', '.join(QUALITIES)}")
    rgba = np.asarray(rgba, np.float32)
    for name, image in (("RGBA", rgba), ("albedo guide", albedo), ("normal guide", normal)):
        if not np.isfinite(image).all():
            raise ValueError(f"the {name} to denoise holds NaN or infinite values")
    alpha = rgba[..., 3:]
    output = np.zeros(rgba.shape[:2] + (3,), np.float32)
    box = covered_box(alpha[..., 0])
    if box is not None:
        output[box] = oidn_filter(rgba[box][..., :3], albedo[box], normal[box], quality=quality, threads=threads)
    return np.concatenate([covered_colour(output, alpha), alpha], axis=-1)


def covered_colour(colour: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """A denoiser's colour (H, W, 3) made a valid premultiplied RGB for coverage ``alpha``
    (H, W, 1): 0 where nothing is covered, never negative."""
    return np.where(alpha > 0, np.maximum(colour, 0.0), 0.0).astype(np.float32)


def oidn_filter(colour: np.ndarray, albedo: np.ndarray, normal: np.ndarray, *, quality: str,
                threads: int) -> np.ndarray:
    """OIDN's HDR filter on whole images (H, W, 3): linear colour, guides prefiltered by OIDN."""
    import pyoidn

    images = [np.ascontiguousarray(image, np.float32) for image in (colour, albedo, normal)]
    output = np.empty_like(images[0])
    device, flt = _filter(threads)
    for name, image in zip(("color", "albedo", "normal", "output"), images + [output]):
        flt.set_image(name, image, pyoidn.OIDN_FORMAT_FLOAT3)
    flt.set_bool("hdr", True)
    flt.set_bool("cleanAux", False)  # OIDN prefilters the guides (module docstring)
    flt.set_quality(getattr(pyoidn, f"OIDN_QUALITY_{quality.upper()}"))
    flt.commit()
    flt.execute()
    _raise_on_error(device, "denoising")
    return output


def denoise_example(layers: dict, settings: DenoiseSettings, threads: int, example_id: str = "the example") -> dict:
    """Replace ``layers["rgb"]`` by its denoised version (keeping the raw one as ``rgb_noisy`` if
    asked); returns the metadata block that records what was done."""
    if settings.denoise != "oidn":
        raise ValueError(f"denoiser {settings.denoise!r} is not one of {', '.join(DENOISERS[1:])}")
    rgba = layers["rgb"]
    albedo, normal = guides_from_maps(rgba[..., 3], layers["mask"][..., 0], layers["albedo_front"],
                                      layers["normal_front"])
    try:
        denoised = denoise_rgba(rgba, albedo, normal, quality=settings.quality, threads=threads)
    except ValueError as error:
        raise ValueError(f"{example_id}: {error}") from error
    if settings.keep_noisy:
        layers["rgb_noisy"] = rgba
    layers["rgb"] = denoised
    return {"denoiser": settings.denoise, "oidn_version": oidn_version(), "filter": "RT", "hdr": True, "clean_aux": False,
            "quality": settings.quality, "threads": int(threads),
            "guides": "front albedo and normals (pixel centre) premultiplied by the RGB's alpha; grazed "
                      "pixels take the nearest hit's values; prefiltered by OIDN", "alpha": "not denoised",
            "region": f"the covered box + {CROP_MARGIN} px, on a {CROP_GRID}-px grid; 0 outside",
            "keep_noisy": settings.keep_noisy}
