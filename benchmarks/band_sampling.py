"""Band-adaptive sampling measured: which band, how many samples, kept raw or denoised, at what cost.

Called by benchmarks/denoise.py for each of its scenes (the four it chooses on and the held-out
one), so its tables and figure hold these rows beside raw and denoised rendering:

    .venv/bin/python benchmarks/denoise.py --json out/bench/denoise.json

For each base spp of BASE_SPPS, each band (width, band_spp) of the grid and each way to finish it
(the denoiser's quality; the band kept raw or denoised), over 2 seeds: relMSE against the 4096-spp
reference inside the mask, over every covered pixel, in the interior and the silhouette band, and
the seconds of the first pass, the band pass and the denoiser. Then the error by distance from the
silhouette (what the band is for), the denoiser's own costs part by part, and a crop window per
band tile against the ray batch dataprep uses.
"""
from __future__ import annotations

import itertools
import statistics
import time

import numpy as np

from dataprep.format.silhouette_band import band_pixels, distance_from_silhouette
from dataprep.render.band import band_samples, band_seed, keep_raw_band, merge
from dataprep.render.denoise import (DenoiseSettings, covered_box, covered_colour, denoise_example, denoise_rgba,
                                     guides_from_maps)
from dataprep.render.shade import shade

BASE_SPPS = (8, 12, 16)
WIDTHS = (1, 2, 3)
BAND_SPPS = (56, 120, 240)          # full multijitter grids (7 x 8, 10 x 12, 15 x 16)
FAST_WIDTHS, FAST_BAND_SPPS = (1, 2), (120, 240)   # OIDN's "fast" quality, on the cheaper bands
DENOISED_CONTROL = (3, 120)         # the same band given to the denoiser instead of kept raw
DISTANCE_BINS = ((0, 0), (1, 1), (2, 2), (3, 3), (4, 5), (6, 10), (11, 10**6))


def finishes() -> list[tuple[int, int, str, bool]]:
    """(width, band_spp, quality, band_denoised) of every setting measured at each base spp;
    (0, 0, "high", True) is the denoiser alone, without a band."""
    grid = [(0, 0, "high", True)]
    grid += [(w, b, "high", False) for w, b in itertools.product(WIDTHS, BAND_SPPS)]
    grid += [(w, b, "fast", False) for w, b in itertools.product(FAST_WIDTHS, FAST_BAND_SPPS)]
    grid += [(0, 0, "fast", True), (*DENOISED_CONTROL, "high", True)]
    return grid


def _timed(fn, *args, **kwargs):
    start = time.perf_counter()
    value = fn(*args, **kwargs)
    return value, time.perf_counter() - start


def _finish(image: np.ndarray, maps: dict, pixels, quality: str, band_denoised: bool, threads: int):
    """The denoiser as render_example runs it, then the band kept raw unless ``band_denoised``."""
    layers = {**maps, "rgb": image}
    denoise_example(layers, DenoiseSettings("oidn", quality), threads)
    return layers["rgb"] if band_denoised or pixels is None else keep_raw_band(layers["rgb"], image, pixels)


def sweep(scene, ref: np.ndarray, masks: dict, seeds: list[int], threads: int, errors, mean_errors) -> list[dict]:
    """Every setting of ``finishes()`` at every base spp; ``errors`` / ``mean_errors`` are denoise.py's."""
    rows = []
    mask = scene.maps["mask"][..., 0]
    for spp in BASE_SPPS:
        shade(scene.rs, scene.camera, spp, 0)  # compiles this spp's kernel
        firsts, first_s = [], []
        for seed in seeds:
            image, seconds = _timed(shade, scene.rs, scene.camera, spp, seed)
            firsts.append(image)
            first_s.append(seconds)
        merged = {}
        for width, band_spp in itertools.product(WIDTHS, BAND_SPPS):
            pixels = band_pixels(mask, firsts[0][..., 3], width)
            band_samples(scene.rs, scene.camera, pixels[:64], band_spp, 0)  # compiles this band spp's kernel
            for k, seed in enumerate(seeds):
                pixels = band_pixels(mask, firsts[k][..., 3], width)
                band, seconds = _timed(band_samples, scene.rs, scene.camera, pixels, band_spp, band_seed(seed))
                merged[width, band_spp, k] = (merge(firsts[k], pixels, band, spp, band_spp), pixels, seconds)
        for width, band_spp, quality, band_denoised in finishes():
            per, band_s, den_s, count = [], [], [], 0
            for k in range(len(seeds)):
                image, pixels, seconds = merged[width, band_spp, k] if width else (firsts[k], None, 0.0)
                final, d = _timed(_finish, image, scene.maps, pixels, quality, band_denoised, threads)
                per.append(errors(final, ref, masks))
                band_s.append(seconds)
                den_s.append(d)
                count = 0 if pixels is None else len(pixels)
            row = {"spp": spp, "band_width": width, "band_spp": band_spp, "quality": quality,
                   "band_denoised": band_denoised, "band_pixels": count, **mean_errors(per),
                   "rgb_s": statistics.median(first_s), "band_s": statistics.median(band_s),
                   "denoise_s": statistics.median(den_s)}
            row["image_s"] = row["rgb_s"] + row["band_s"] + row["denoise_s"]
            row["example_s"] = row["image_s"] + scene.geometry_s
            rows.append(row)
    return rows


def label(row: dict) -> str:
    if not row["band_width"]:
        return f"{row['spp']} spp + OIDN {row['quality']}"
    kept = "denoised" if row["band_denoised"] else "raw"
    return f"{row['spp']} spp, band {row['band_width']} px +{row['band_spp']} spp ({kept}), OIDN {row['quality']}"


def setting(row: dict) -> tuple:
    return row["spp"], row["band_width"], row["band_spp"], row["quality"], row["band_denoised"]


def choose(results: list[dict], held_out: str) -> dict | None:
    """The setting whose denoised error is at most raw 64 spp's inside the mask AND over every
    covered pixel on every scene but the held-out one, at the least mean seconds (RGB + band +
    denoiser) over those scenes. None when no setting of the grid qualifies."""
    chosen_on = [r for r in results if r["scene"] != held_out]
    candidates = {}
    for result in chosen_on:
        base = result["baseline"]
        for row in result["band"]:
            ok = row["relmse_mask"] <= base["relmse_mask"] and row["relmse_covered"] <= base["relmse_covered"]
            candidates.setdefault(setting(row), []).append((ok, row["image_s"]))
    passing = {key: statistics.mean(s for _, s in v) for key, v in candidates.items()
               if len(v) == len(chosen_on) and all(ok for ok, _ in v)}
    if not passing:
        return None
    best = min(passing, key=passing.get)
    return dict(zip(("spp", "band_width", "band_spp", "quality", "band_denoised"), best))


def row_for(result: dict, chosen: dict) -> dict:
    return next(r for r in result["band"] if setting(r) == tuple(chosen.values()))


def distance_profile(scene, ref: np.ndarray, images: dict[str, np.ndarray]) -> dict:
    """relMSE by chessboard distance from the silhouette (the band's own measure), over covered pixels."""
    distance = distance_from_silhouette(scene.maps["mask"][..., 0])
    covered = ref[..., 3] > 0
    out = {"pixels": {f"{lo}-{hi}" if hi < 10**6 else f">={lo}": int((covered & (distance >= lo) & (distance <= hi)).sum())
                      for lo, hi in DISTANCE_BINS}}
    for name, image in images.items():
        d = ((image[..., :3] - ref[..., :3]) ** 2 / (ref[..., :3] ** 2 + 0.01)).mean(-1)
        values = {}
        for lo, hi in DISTANCE_BINS:
            chosen = d[covered & (distance >= lo) & (distance <= hi)]
            values[f"{lo}-{hi}" if hi < 10**6 else f">={lo}"] = float(chosen.mean()) if chosen.size else None
        out[name] = values
    return out


def profile_table(profile: dict) -> str:
    bins = list(profile["pixels"])
    lines = ["| px from the silhouette | " + " | ".join(bins) + " |", "|---" * (len(bins) + 1) + "|",
             "| covered pixels | " + " | ".join(f"{profile['pixels'][b]:,}" for b in bins) + " |"]
    for name, values in profile.items():
        if name != "pixels":
            lines.append(f"| {name} | " + " | ".join("" if values[b] is None else f"{values[b]:.2e}" for b in bins) + " |")
    return "\n".join(lines)


def oidn_costs(scene, spp: int, threads: int) -> dict:
    """Where the denoiser's seconds go on one example: the guides, the box, OIDN itself per quality
    and thread count, and the output's clean-up (medians of 5 after one untimed call)."""
    from dataprep.render.denoise import oidn_filter

    def median_s(fn, *args, **kwargs):
        fn(*args, **kwargs)
        return statistics.median(_timed(fn, *args, **kwargs)[1] for _ in range(5))

    m = scene.maps
    rgba = shade(scene.rs, scene.camera, spp, 1)
    guides = guides_from_maps(rgba[..., 3], m["mask"][..., 0], m["albedo_front"], m["normal_front"])
    box = covered_box(rgba[..., 3])
    crop = [np.ascontiguousarray(x[box][..., :3], np.float32) for x in (rgba, *guides)]
    out = {"box_fraction": (box[0].stop - box[0].start) * (box[1].stop - box[1].start) / rgba[..., 3].size,
           "guides_s": median_s(guides_from_maps, rgba[..., 3], m["mask"][..., 0], m["albedo_front"], m["normal_front"]),
           "box_s": median_s(covered_box, rgba[..., 3]),
           "clean_up_s": median_s(lambda: np.concatenate([covered_colour(rgba[..., :3], rgba[..., 3:]), rgba[..., 3:]], -1)),
           "whole_s": median_s(denoise_rgba, rgba, *guides, threads=threads)}
    for quality, t in itertools.product(("high", "fast"), sorted({1, threads})):
        out[f"oidn_{quality}_{t}_threads_s"] = median_s(oidn_filter, *crop, quality=quality, threads=t)
    return out


def crop_window_cost(scene, spp: int, band_spp: int, width: int, tile: int = 32, tiles: int = 6) -> dict:
    """Mitsuba's crop window per band tile against dataprep's ray batch, for the same band: a new
    sensor per tile (Mitsuba 3.9's Python API has no way to move a film's crop window), timed over
    ``tiles`` tiles and scaled to the band's tile count; and the pixels each traces."""
    from dataprep.render.scene import OPENCV_TO_MITSUBA_SENSOR
    from dataprep.variant import mitsuba

    mi = mitsuba()
    import drjit as dr

    camera = scene.camera
    first = shade(scene.rs, camera, spp, 1)
    pixels = band_pixels(scene.maps["mask"][..., 0], first[..., 3], width)
    band_samples(scene.rs, camera, pixels, band_spp, 0)
    batch_s = statistics.median(_timed(band_samples, scene.rs, camera, pixels, band_spp, 1)[1] for _ in range(3))
    rows, cols = np.divmod(pixels, camera.width)
    cells = sorted(set(zip((rows // tile).tolist(), (cols // tile).tolist())))
    pose = mi.ScalarTransform4f((camera.cam_to_world @ OPENCV_TO_MITSUBA_SENSOR).tolist())
    fov = float(np.degrees(2 * np.arctan((camera.width / 2) / camera.K[0, 0])))
    start = time.perf_counter()
    for ty, tx in cells[:tiles]:
        sensor = mi.load_dict({"type": "perspective", "fov_axis": "x", "fov": fov, "to_world": pose,
                               "sampler": {"type": scene.rs.sampler, "sample_count": band_spp},
                               "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                                        "pixel_format": "rgba", "rfilter": {"type": "box"},
                                        "crop_offset_x": tx * tile, "crop_offset_y": ty * tile,
                                        "crop_width": tile, "crop_height": tile}})
        np.array(mi.render(scene.rs.mi_scene, sensor=sensor, spp=band_spp, seed=dr.opaque(mi.UInt32, 1)))
    per_tile = (time.perf_counter() - start) / min(tiles, len(cells))
    return {"band_pixels": int(len(pixels)), "tiles": len(cells), "tile": tile,
            "tile_pixels": len(cells) * tile * tile, "batch_s": batch_s, "crop_s_per_tile": per_tile,
            "crop_s": per_tile * len(cells)}


def grid_table(results: list[dict], held_out: str) -> str:
    """Every setting of the grid: its worst error ratio to raw 64 spp over the scenes it is chosen
    on (inside the mask, over every covered pixel), the held-out scene's ratios, and its seconds."""
    tuned = [r for r in results if r["scene"] != held_out]
    held = next((r for r in results if r["scene"] == held_out), None)
    lines = ["| setting | mask (worst) | covered (worst) | held out: mask, covered | s (RGB + band + denoiser, mean) "
             "| speed-up vs raw 64 (least) |", "|---|---|---|---|---|---|"]
    for row in tuned[0]["band"]:
        key = setting(row)
        rows = [next(r for r in result["band"] if setting(r) == key) for result in tuned]
        mask = max(r["relmse_mask"] / t["baseline"]["relmse_mask"] for r, t in zip(rows, tuned))
        covered = max(r["relmse_covered"] / t["baseline"]["relmse_covered"] for r, t in zip(rows, tuned))
        speed = min(t["baseline"]["rgb_s"] / r["image_s"] for r, t in zip(rows, tuned))
        other = ""
        if held is not None:
            h = next(r for r in held["band"] if setting(r) == key)
            other = f"{h['relmse_mask'] / held['baseline']['relmse_mask']:.2f}, {h['relmse_covered'] / held['baseline']['relmse_covered']:.2f}"
        mark = "**" if mask <= 1 and covered <= 1 else ""
        lines.append(f"| {label(row)} | {mark}{mask:.2f}{mark} | {mark}{covered:.2f}{mark} | {other} | "
                     f"{statistics.mean(r['image_s'] for r in rows):.3f} | {speed:.2f}x |")
    return "\n".join(lines)
