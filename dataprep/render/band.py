"""Band-adaptive sampling: extra path-traced samples for the covered pixels next to the silhouette.

Why (docs/performance.md, "Render: band-adaptive sampling"): after OIDN the error left in a
denoised example sits in the band next to the background, where a pixel has few like neighbours
and the denoiser keeps the edge; inside the silhouette it removes most of the noise. So after the
geometry maps the band's pixels are path traced again, and each is merged with the first pass by
sample count, before the denoiser.

Which pixels (``dataprep.format.silhouette_band.band_pixels``): every covered pixel (a
pixel-centre hit, or alpha > 0 in the first pass) within ``width`` pixels, chessboard distance, of
a pixel whose centre misses the scan. The set is a pure function of the stored ``mask`` and
``rgb.A``, so ``dataprep verify`` recomputes it and checks the recorded count.

How (``band_samples``): one wavefront of ``pixels x spp`` camera rays through Mitsuba's own sensor
and integrator (``Sensor.sample_ray_differential``, ``Integrator.sample``), as ``mi.render`` makes
them, the sample positions drawn by the job's sampler with ``spp`` samples per band pixel (so
multijitter stratifies each pixel's samples as in the first pass), seeded with ``band_seed``, a
stream of its own. Each band pixel's samples are summed in float64 in numpy, in a fixed order:
with the same inputs and thread count the same bytes (tests/dataprep/render/test_band.py). Written
by hand: Mitsuba renders whole films or crop windows, and Mitsuba 3.9's Python API cannot move a
film's crop window, so a window per band tile is a new sensor per tile (measured in
benchmarks/band_sampling.py: 0.72 s per 32-px tile, 48 s for one 512^2 view's 1-px band, which the ray
batch traces in 0.24 s; the tiles also hold 19.5x the band's pixels).

With a denoiser the band keeps its raw samples (``band_denoised`` false, the default): OIDN filters
the merged image, and the band's pixels then take back their raw values. Measured on the four
benchmark scenes (docs/performance.md), the silhouette region denoised stayed at 0.69-2.66x raw 64
spp's error with +120 spp on a 6-px band: next to the background OIDN keeps the edge but biases it,
so extra samples under the denoiser bought little; kept raw they reduce the band's error as
1 / spp does (0.44-0.78x raw 64's at 16 + 120 spp on a 1-px band).

The merge is exact for the box filter the films use: a pixel's value is the mean of its samples'
radiance (0 for a miss) and its alpha the fraction that hit, so the merged pixel is
``(spp_1 x first + spp_2 x band) / (spp_1 + spp_2)``, RGB premultiplied as before.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataprep.format.silhouette_band import band_pixels
from dataprep.render.cameras import Camera
from dataprep.render.samplers import check_sampler
from dataprep.render.scene import RenderScene
from dataprep.variant import mitsuba

# The band pass's seed is the example's seed with these bits flipped, so its samples are a stream
# apart from the first pass's (the same seed would give band lane i the first pass's lane i numbers).
BAND_SEED_XOR = 0x9E3779B9


@dataclass(frozen=True)
class BandSettings:
    """The job's ``[render] band_width``, ``band_spp`` (0 and 0: no band pass) and ``band_denoised``."""

    width: int = 0          # pixels from the silhouette (chessboard distance) that get extra samples
    spp: int = 0            # extra samples per band pixel, on top of the job's spp
    denoised: bool = False  # with a denoiser: the band takes the denoiser's output (False: keeps its raw samples)

    @classmethod
    def chosen(cls, width: int, spp: int, denoised: bool = False) -> "BandSettings | None":
        """The settings a job asks for; None for no band pass."""
        return None if width == 0 and spp == 0 else cls(width, spp, denoised)


def check_request(width: int, spp: int, sampler: str, denoised: bool = False, denoise: str = "none") -> None:
    """ValueError for band settings that contradict each other or that the sampler cannot honour."""
    if width < 0 or spp < 0:
        raise ValueError(f"band_width (--band-width) = {width}, band_spp (--band-spp) = {spp}: neither may be negative")
    if (width == 0) != (spp == 0):
        raise ValueError(f"band_width (--band-width) = {width}, band_spp (--band-spp) = {spp}: give both (a band "
                         "pass) or neither")
    if denoised and (spp == 0 or denoise == "none"):
        raise ValueError("band_denoised (--band-denoised) needs a band pass and a denoiser (band_width, band_spp and "
                         "denoise = \"oidn\")")
    if spp:
        try:
            check_sampler(sampler, spp)
        except ValueError as error:
            raise ValueError(f"band_spp (--band-spp): {error}") from None


def band_seed(seed: int) -> int:
    return (int(seed) ^ BAND_SEED_XOR) & 0xFFFFFFFF


# Lanes (pixels x samples) per kernel launch of the band pass. Each lane leaves 4 float32 outputs in
# Dr.Jit, their numpy copies and the stacked array (~48 bytes a lane, counted, not measured), so the
# band of a 4096^2 view at width 3 and +240 spp (~50M lanes) would want ~2.4 GB at once; in launches
# of at most this many lanes ~200 MB, whatever the resolution. paper_512's band (~0.4M lanes) is one launch.
MAX_LANES = 1 << 22


def band_samples(rs: RenderScene, camera: Camera, pixels: np.ndarray, spp: int, seed: int,
                 max_lanes: int = MAX_LANES) -> np.ndarray:
    """(len(pixels), 4) float32: each pixel's mean RGBA over ``spp`` new samples (premultiplied
    RGB, alpha the fraction of samples that hit), seeded with ``seed`` (already the band's).

    The pixels go in launches of at most ``max_lanes`` lanes (whole pixels each); launch c is
    seeded with ``chunk_seed(seed, c)``, so launch 0 is the whole band whenever it fits."""
    check_sampler(rs.sampler, spp)
    rs.set_camera(camera)
    pixels = np.asarray(pixels, np.int64)
    per_launch = max(1, int(max_lanes) // int(spp))
    chunks = [_band_launch(rs, camera, pixels[start:start + per_launch], spp, chunk_seed(seed, c))
              for c, start in enumerate(range(0, len(pixels), per_launch))]
    return np.concatenate(chunks) if chunks else np.zeros((0, 4), np.float32)


def chunk_seed(seed: int, chunk: int) -> int:
    """The seed of the band pass's launch ``chunk``: the band's own for launch 0; the others a
    stream apart (the same seed would repeat launch 0's random numbers lane for lane)."""
    return (int(seed) + 0x6A09E667 * int(chunk)) & 0xFFFFFFFF


def _band_launch(rs: RenderScene, camera: Camera, pixels: np.ndarray, spp: int, seed: int) -> np.ndarray:
    """One kernel launch of the band pass over ``pixels``."""
    mi = mitsuba()
    import drjit as dr

    scene = rs.mi_scene
    sensor = scene.sensors()[0]
    width, height = camera.width, camera.height
    sampler = mi.load_dict({"type": rs.sampler, "sample_count": int(spp)})
    lanes = len(pixels) * int(spp)
    # As mi.render does: the spp lanes of each pixel form one sequence, which multijitter
    # stratifies (without this every lane is a sequence of its own and the samples are independent).
    sampler.set_samples_per_wavefront(int(spp))
    sampler.seed(dr.opaque(mi.UInt32, int(seed) & 0xFFFFFFFF), lanes)
    # Lanes of one pixel are consecutive, as in mi.render: the sampler stratifies them together.
    lane = dr.arange(mi.UInt32, lanes)
    pixel = dr.gather(mi.UInt32, mi.UInt32(pixels.astype(np.uint32)), lane // dr.opaque(mi.UInt32, int(spp)))
    position = mi.Vector2f(mi.Float(pixel % dr.opaque(mi.UInt32, width)), mi.Float(pixel // dr.opaque(mi.UInt32, width)))
    position += sampler.next_2d()
    film_position = mi.Vector2f(position.x / dr.opaque(mi.Float, width), position.y / dr.opaque(mi.Float, height))
    ray, weight = sensor.sample_ray_differential(0.0, 0.0, film_position, mi.Point2f(0.5))
    radiance, valid, _ = scene.integrator().sample(scene, sampler, ray, None, True)
    radiance = radiance * weight
    channels = [radiance[0], radiance[1], radiance[2], dr.select(valid, mi.Float(1.0), mi.Float(0.0))]
    dr.eval(*channels)
    samples = np.stack([np.asarray(channel, np.float32) for channel in channels])  # (4, lanes)
    total = samples.reshape(4, len(pixels), int(spp)).sum(axis=2, dtype=np.float64)
    return (total / spp).T.astype(np.float32)


def merge(rgba: np.ndarray, pixels: np.ndarray, band: np.ndarray, first_spp: int, band_spp: int) -> np.ndarray:
    """The first pass's (H, W, 4) image with its ``pixels`` replaced by the sample-count-weighted
    mean of both passes."""
    merged = np.array(rgba, np.float32)
    flat = merged.reshape(-1, 4)
    first = flat[pixels].astype(np.float64)
    flat[pixels] = ((first_spp * first + band_spp * band.astype(np.float64)) / (first_spp + band_spp)).astype(np.float32)
    return merged


def sample_band(rs: RenderScene, camera: Camera, rgba: np.ndarray, mask: np.ndarray, settings: BandSettings,
                first_spp: int, seed: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """The RGB with its band re-sampled, the band's pixels, and the metadata block that records it."""
    pixels = band_pixels(mask, rgba[..., 3], settings.width)
    stream = band_seed(seed)
    band = band_samples(rs, camera, pixels, settings.spp, stream)
    record = {"width": settings.width, "spp": settings.spp, "pixels": int(len(pixels)), "seed": stream,
              "pixel_spp": f"{first_spp + settings.spp} in the band, {first_spp} elsewhere",
              "selection": "covered pixels (centre hit or alpha > 0) within width px (chessboard) of a pixel "
                           "whose centre misses the scan",
              "merge": "mean of both passes' samples, weighted by their counts",
              "denoised": settings.denoised}
    return merge(rgba, pixels, band, first_spp, settings.spp), pixels, record


def keep_raw_band(denoised: np.ndarray, raw: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """The denoised (H, W, 4) image with the band's ``pixels`` set back to their raw values."""
    kept = np.array(denoised, np.float32)
    kept.reshape(-1, 4)[pixels] = np.asarray(raw, np.float32).reshape(-1, 4)[pixels]
    return kept
