"""Error against a high-spp reference vs seconds per example: raw path tracing, our OIDN denoising, and Cycles.

    .venv/bin/python benchmarks/denoise.py                       # 2 scans x 2 HDRIs, 512x512, reference 4096 spp (~15 min)
    .venv/bin/python benchmarks/denoise.py --resolution 128 --reference-spp 1024 --scenes 1 --no-cycles --no-pipeline
    .venv/bin/python benchmarks/denoise.py --json out/bench/denoise.json --figure docs/images/denoise_error_vs_time.png
    .venv/bin/python benchmarks/denoise.py --replot out/bench/denoise.json       # the band table and the figure again

Scenes: CesiumMan (../shared/assets) and the synthetic person (dataprep.synth.procedural, seed 0), each under
both bundled HDRIs, one camera at yaw 30 degrees. For each scene:
- a reference RGB at --reference-spp (multijitter; cached under --cache, keyed by every setting);
- for each spp in SPPS, raw and denoised (dataprep.render.denoise, the job's `denoise = "oidn"`): relMSE in
  linear HDR inside the pixel-centre mask, over every pixel the reference covers (alpha > 0), in the
  interior (2 px inside the mask) and in the silhouette band (covered, not interior); PSNR / SSIM of the model's
  conditioning image (model.normalise.tone_map, [-1, 1], data range 2) over the same pixels; seconds
  of the RGB, of the denoiser, and per example (RGB + denoiser + geometry maps and mask);
- the region study (OIDN on the covered box dataprep filters against the whole frame: seconds,
  error, and the distance between the two outputs), on every scene;
- the guide study (how the guide images are prepared, docs/performance.md), and the OIDN quality
  levels, at a few spp (first scene).
Then: the spp at which denoised output matches raw 64 spp's error, the speed-up there; Cycles
(benchmarks/cycles_render.py, .venv-blender) with its own OIDN and adaptive sampling at equal error
on the first scene, against its own reference; and dataprep's whole shard pipeline (render_stages)
on paper_512.toml as it was (64 spp, no denoiser) and at the chosen default, side by side.
relMSE = mean over pixels and channels of (x - ref)^2 / (ref^2 + 0.01); the targets use it inside the
pixel-centre mask, the tables add every covered pixel, the interior and the silhouette band.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))  # peers.py / render_stages.py beside this file

import band_sampling  # noqa: E402
from dataprep.render.denoise import (covered_box, covered_colour, denoise_rgba, guides_from_maps, oidn_filter,  # noqa: E402
                              oidn_version)
from dataprep.render.example import Lighting, render_example  # noqa: E402
from dataprep.format.exr import encode_example, exr_threads  # noqa: E402
from dataprep.inputs.hdri import load_environment  # noqa: E402
from dataprep.render.observe import observe  # noqa: E402
from dataprep.render.scene import bounding_sphere, build_scene  # noqa: E402
from dataprep.render.shade import shade  # noqa: E402
from dataprep.synth.procedural import write_synth_person  # noqa: E402
from dataprep.variant import mitsuba  # noqa: E402
from dataprep.inputs.prepare import prepare_scan  # noqa: E402
from dataprep.render.views import ViewSettings, camera_for  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
# Multijitter takes full grids only (dataprep.render.samplers.check_sampler): 30 and 132 stand for 32 and 128;
# 24 (4 x 6) is where the denoised error first reached raw 64 spp's on every scene.
SPPS = (4, 8, 16, 24, 30, 64, 132)
BASELINE_SPP = 64
GUIDE_SPPS = (8, 24, 64)
QUALITY_SPP = 24
RELMSE_EPS = 0.01
YAW_DEG = 30.0
MAX_DEPTH = 8


# ---------------------------------------------------------------------------------------- errors
def regions(reference: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """mask: the example's pixel-centre mask (the targets' region); covered: every pixel the
    reference touches (alpha > 0, all mixed pixels too); interior: 2 px inside the mask;
    silhouette: covered but not interior."""
    covered = reference[..., 3] > 0
    interior = ndimage.binary_erosion(mask > 0, iterations=2)
    return {"mask": mask > 0, "covered": covered, "interior": interior, "silhouette": covered & ~interior}


def relmse(x: np.ndarray, ref: np.ndarray, where: np.ndarray) -> float:
    d = (x[where, :3] - ref[where, :3]) ** 2 / (ref[where, :3] ** 2 + RELMSE_EPS)
    return float(d.mean())


def errors(x: np.ndarray, ref: np.ndarray, masks: dict) -> dict:
    from model.metrics import psnr, ssim
    from model.normalise import tone_map

    a, b = tone_map(x[..., :3]), tone_map(ref[..., :3])
    out = {f"relmse_{name}": relmse(x, ref, where) for name, where in masks.items()}
    out["psnr"] = psnr(a, b, masks["mask"], data_range=2.0)
    out["ssim"] = ssim(a, b, data_range=2.0, mask=masks["mask"])
    return out


def mean_errors(rows: list[dict]) -> dict:
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    value = fn(*args, **kwargs)
    return value, time.perf_counter() - start


# ---------------------------------------------------------------------------------------- scenes
@dataclasses.dataclass
class Scene:
    name: str
    scan: object
    environment: object
    camera: object
    rs: object
    maps: dict
    geometry_s: float
    encode_s: float = 0.0   # one example's EXR (every layer), as a shard writer encodes it


# Held out: chosen before any band setting was measured and never used to choose one. Keenan
# Crane's Spot (a real third-party textured scan, the only one in ../shared/assets besides CesiumMan;
# not a human: a cow, whose thin legs, ears and horns are the silhouette detail a human's hands and hair
# make) under the outdoor HDRI.
HELD_OUT = ("spot", "potsdamer")


def make_scenes(tmp: Path, resolution: int, count: int, held_out: bool = True) -> list[Scene]:
    synth = write_synth_person(tmp / "synth_person", seed=0)
    scans = {"CesiumMan": ASSETS / "scans" / "CesiumMan" / "CesiumMan.glb", "synthetic": synth,
             HELD_OUT[0]: ASSETS / "scans" / "spot" / "spot_triangulated.obj"}
    hdris = {"studio": ASSETS / "hdri" / "studio_small_03_1k.hdr", "potsdamer": ASSETS / "hdri" / "potsdamer_platz_1k.hdr"}
    scenes = []
    for scan_name, scan_path in scans.items():
        if scan_name == HELD_OUT[0] and not held_out:
            continue
        scan = prepare_scan(scan_path)
        _, radius = bounding_sphere(scan.vertices)
        camera = camera_for(radius, YAW_DEG, ViewSettings(resolution=resolution))
        for hdri_name, hdri_path in hdris.items():
            if scan_name == HELD_OUT[0] and hdri_name != HELD_OUT[1]:
                continue
            if scan_name != HELD_OUT[0] and len(scenes) == count:
                continue
            environment = load_environment(hdri_path)
            rs = build_scene(scan, camera, environment, max_depth=MAX_DEPTH)
            rs.set_environment(0.0, environment.scale_for(0.0))
            for _ in range(3):  # compiles the kernels; the first calls after a scene build also pay for its lazy set-up
                maps = observe(rs, camera)
            geometry_s = statistics.median(timed(observe, rs, camera)[1] for _ in range(3))
            scenes.append(Scene(f"{scan_name} / {hdri_name}", scan, environment, camera, rs, maps, geometry_s))
    return scenes


def reference(scene: Scene, spp: int, cache: Path) -> np.ndarray:
    mi = mitsuba()
    key = hashlib.sha256(json.dumps([scene.name, scene.camera.to_json(), spp, MAX_DEPTH, mi.__version__,
                                     len(scene.scan.faces)], sort_keys=True).encode()).hexdigest()[:16]
    path = cache / f"reference_{key}.npy"
    if path.exists():
        return np.load(path)
    print(f"  reference at {spp} spp ...", flush=True)
    image = shade(scene.rs, scene.camera, spp, 10_000_019)
    cache.mkdir(parents=True, exist_ok=True)
    np.save(path, image)
    return image


# ---------------------------------------------------------------------------------------- guides
def aov_render(scene: Scene, spp: int, seed: int):
    """The albedo and shading-normal AOVs (Mitsuba's aov integrator, nothing path traced) at the
    RGB's spp and seed: the same pixel samples as the colour (measured: bit-identical to the AOVs of
    an aov integrator wrapping the path tracer), so guides filtered exactly like the colour, at
    the cost of a primary-ray render."""
    mi = mitsuba()
    import drjit as dr
    integrator = mi.load_dict({"type": "aov", "aovs": "al:albedo,nn:sh_normal"})
    image = np.array(mi.render(scene.rs.mi_scene, scene.rs.params, spp=spp, seed=dr.opaque(mi.UInt32, seed),
                               integrator=integrator), np.float32)
    return image[..., 0:3], image[..., 3:6]


def guide_study(scene: Scene, ref: np.ndarray, masks: dict, seeds: list[int]) -> list[dict]:
    """relMSE of each way of preparing the guides, at GUIDE_SPPS."""
    import pyoidn
    rows = []
    m = scene.maps
    for spp in GUIDE_SPPS:
        aov_render(scene, spp, 0)  # compiles
        aov_render(scene, 4, 0)
        per = {}
        for seed in seeds:
            rgba, rgb_s = timed(shade, scene.rs, scene.camera, spp, seed)
            (albedo_aov, normal_aov), aov_s = timed(aov_render, scene, spp, seed)
            (albedo_aov4, normal_aov4), aov4_s = timed(aov_render, scene, 4, seed + 1000)
            premultiplied = guides_from_maps(rgba[..., 3], m["mask"][..., 0], m["albedo_front"], m["normal_front"])

            def oidn(albedo=None, normal=None, clean=False):  # pyoidn's one call, then the alpha/background rule
                aux = [None if g is None else np.ascontiguousarray(g, np.float32) for g in (albedo, normal)]
                out = pyoidn.denoise(np.ascontiguousarray(rgba[..., :3]), *aux, hdr=True, clean_aux=clean)
                return np.concatenate([covered_colour(out, rgba[..., 3:]), rgba[..., 3:]], -1)

            variants = {
                "raw (no denoiser)": rgba,
                "colour only": oidn(),
                "pixel-centre maps as stored (the issue's first run)": oidn(m["albedo_front"], m["normal_front"]),
                "maps x alpha, grazed filled, told clean": oidn(*premultiplied, clean=True),
                "maps x alpha, grazed filled, prefiltered (dataprep)": denoise_rgba(rgba, *premultiplied, threads=os.cpu_count()),
                "aov render, the RGB's samples": oidn(albedo_aov, normal_aov),
                "aov render, 4 spp of other samples": oidn(albedo_aov4, normal_aov4),
            }
            for name, image in variants.items():
                per.setdefault(name, []).append(errors(image, ref, masks))
            per.setdefault("_cost", []).append({"aov_s": aov_s, "aov4_s": aov4_s, "rgb_s": rgb_s})
        cost = mean_errors(per.pop("_cost"))
        for name, rows_ in per.items():
            rows.append({"spp": spp, "guides": name, **mean_errors(rows_),
                         "guide_rays_over_rgb": (cost["aov_s"] if "RGB's samples" in name else cost["aov4_s"]
                                                 if "4 spp" in name else 0.0) / cost["rgb_s"]})
    return rows


# ----------------------------------------------------------------------------------------- sweep
def sweep(scene: Scene, ref: np.ndarray, masks: dict, seeds: list[int], threads: int) -> list[dict]:
    rows = []
    for spp in SPPS:
        shade(scene.rs, scene.camera, spp, 0)  # compiles this spp's kernel
        raw_rows, den_rows, rgb_s, den_s = [], [], [], []
        for seed in seeds:
            rgba, seconds = timed(shade, scene.rs, scene.camera, spp, seed)
            rgb_s.append(seconds)
            guides = guides_from_maps(rgba[..., 3], scene.maps["mask"][..., 0], scene.maps["albedo_front"],
                                      scene.maps["normal_front"])
            denoised, seconds = timed(denoise_rgba, rgba, *guides, threads=threads)
            den_s.append(seconds)
            raw_rows.append(errors(rgba, ref, masks))
            den_rows.append(errors(denoised, ref, masks))
        for method, rows_, extra in (("raw", raw_rows, 0.0), ("oidn", den_rows, statistics.median(den_s))):
            rgb = statistics.median(rgb_s)
            rows.append({"spp": spp, "method": method, **mean_errors(rows_), "rgb_s": rgb, "denoise_s": extra,
                         "image_s": rgb + extra, "example_s": rgb + extra + scene.geometry_s})
    return rows


def quality_study(scene: Scene, ref: np.ndarray, masks: dict, seeds: list[int], threads: int) -> list[dict]:
    rows = []
    for quality in ("high", "balanced", "fast"):
        per, secs = [], []
        for seed in seeds:
            rgba = shade(scene.rs, scene.camera, QUALITY_SPP, seed)
            guides = guides_from_maps(rgba[..., 3], scene.maps["mask"][..., 0], scene.maps["albedo_front"],
                                      scene.maps["normal_front"])
            denoise_rgba(rgba, *guides, quality=quality, threads=threads)  # first call sets up this quality
            image, seconds = timed(denoise_rgba, rgba, *guides, quality=quality, threads=threads)
            per.append(errors(image, ref, masks))
            secs.append(seconds)
        rows.append({"quality": quality, "spp": QUALITY_SPP, **mean_errors(per), "denoise_s": statistics.median(secs)})
    return rows


def region_study(scene: Scene, ref: np.ndarray, masks: dict, seeds: list[int], threads: int) -> dict:
    """The covered box dataprep filters against OIDN on the whole frame, at QUALITY_SPP: the box's
    share of the frame, seconds of each, each one's error, and how far the box's output is from
    the full frame's (relMSE over the covered pixels, the full frame as the reference)."""
    per, full_s, box_s, apart, fractions = {"full": [], "box": []}, [], [], [], []
    for seed in seeds:
        rgba = shade(scene.rs, scene.camera, QUALITY_SPP, seed)
        rows, cols = covered_box(rgba[..., 3])
        fractions.append((rows.stop - rows.start) * (cols.stop - cols.start) / rgba[..., 3].size)
        guides = guides_from_maps(rgba[..., 3], scene.maps["mask"][..., 0], scene.maps["albedo_front"],
                                  scene.maps["normal_front"])
        boxed, seconds = timed(denoise_rgba, rgba, *guides, threads=threads)
        box_s.append(seconds)
        colour, seconds = timed(oidn_filter, rgba[..., :3], *guides, quality="high", threads=threads)
        full_s.append(seconds)
        full = np.concatenate([covered_colour(colour, rgba[..., 3:]), rgba[..., 3:]], -1)
        per["full"].append(errors(full, ref, masks))
        per["box"].append(errors(boxed, ref, masks))
        apart.append(relmse(boxed, full, masks["covered"]))
    return {"spp": QUALITY_SPP, "box_fraction": float(np.mean(fractions)),
            "full_s": statistics.median(full_s), "box_s": statistics.median(box_s),
            "relmse_mask_full": mean_errors(per["full"])["relmse_mask"],
            "relmse_mask_box": mean_errors(per["box"])["relmse_mask"], "relmse_box_vs_full": float(np.mean(apart))}


def determinism(scene: Scene) -> dict:
    """Same inputs -> same bytes, per thread count; and whether 1 and 2 threads agree."""
    rgba = shade(scene.rs, scene.camera, 4, 1)
    guides = guides_from_maps(rgba[..., 3], scene.maps["mask"][..., 0], scene.maps["albedo_front"], scene.maps["normal_front"])
    runs = {t: [denoise_rgba(rgba, *guides, threads=t).tobytes() for _ in range(2)] for t in (1, 2)}
    one, two = (np.frombuffer(runs[t][0], np.float32) for t in (1, 2))
    return {"repeat_identical_1_thread": runs[1][0] == runs[1][1], "repeat_identical_2_threads": runs[2][0] == runs[2][1],
            "1_vs_2_threads_identical": runs[1][0] == runs[2][0], "1_vs_2_threads_max_abs_diff": float(np.abs(one - two).max())}


def band_image(scene: Scene, band: dict, seed: int) -> np.ndarray:
    """One example's RGB as dataprep renders it (render_example) with the band setting ``band``."""
    from dataprep.render.band import BandSettings
    from dataprep.render.denoise import DenoiseSettings

    settings = BandSettings.chosen(band["band_width"], band["band_spp"], band["band_denoised"] if band["band_width"] else False)
    layers, _ = render_example(scene.rs, scene.scan, scene.environment, scene.camera, Lighting(), spp=band["spp"],
                               seed=seed, example_id="band", denoise=DenoiseSettings("oidn", band["quality"]), band=settings)
    return layers["rgb"]


def matching_spp(rows: list[dict], target: float) -> dict | None:
    """The cheapest denoised row whose relMSE inside the mask is at most the target."""
    ok = [r for r in rows if r["method"] == "oidn" and r["relmse_mask"] <= target]
    return min(ok, key=lambda r: r["image_s"]) if ok else None


# ---------------------------------------------------------------------------------------- Cycles
def cycles_at_equal_error(scene: Scene, target: float, reference_spp: int, cache: Path) -> dict:
    """Cycles' cheapest setting (denoised with its OIDN, adaptive sampling on or off) whose relMSE
    against its own converged image is at most ours at raw 64 spp, with its normal/depth/diffuse
    passes on; timed as in peers.py (persistent data, the first render untimed)."""
    import peers

    def run(tmp: Path, spp: int, name: str, *, denoise: bool, adaptive: float, seeds: list[int]):
        job = peers.write_job(tmp, scene.scan, scene.camera, scene.environment, 0.0, scene.environment.scale_for(0.0),
                              spp, seeds, True, name)
        data = json.loads(job.read_text())
        data.update(denoise=denoise, adaptive_threshold=adaptive)
        job.write_text(json.dumps(data))
        info, images = peers.run_cycles(job)
        return info, [img["Combined"] for img in images]

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ref_path = cache / f"cycles_reference_{hashlib.sha256(scene.name.encode()).hexdigest()[:8]}_{reference_spp}_{scene.camera.width}.npy"
        if ref_path.exists():
            cycles_ref = np.load(ref_path)
        else:
            print(f"  Cycles reference at {reference_spp} spp ...", flush=True)
            _, images = run(tmp, reference_spp, "reference", denoise=False, adaptive=0.0, seeds=[7])
            cycles_ref = images[0]
            cache.mkdir(parents=True, exist_ok=True)
            np.save(ref_path, cycles_ref)
        masks = regions(cycles_ref, scene.maps["mask"][..., 0])
        # Its best settings are searched, not assumed: denoised from 1 spp up, and adaptive sampling at
        # Cycles' default threshold (0.01) and a looser one (0.05), which stops sooner.
        for denoise, adaptive, spps in ((False, 0.0, (64,)), (True, 0.0, (1, 2, 4, 8, 16, 32, 64)),
                                        (True, 0.01, (16, 32, 64, 128)), (True, 0.05, (16, 64))):
            for spp in spps:
                info, images = run(tmp, spp, f"c{spp}_{int(denoise)}_{adaptive}", denoise=denoise, adaptive=adaptive,
                                   seeds=[0, 1, 2])
                errs = mean_errors([errors(image, cycles_ref, masks) for image in images])
                rows.append({"spp": spp, "denoise": denoise, "adaptive_threshold": adaptive, **errs,
                             "example_s": info["median_later_render_s"], "first_render_s": info["first_render_s"]})
                print(f"  Cycles {spp} spp denoise={denoise} adaptive={adaptive}: relMSE {errs['relmse_mask']:.2e}, "
                      f"{info['median_later_render_s']:.2f} s", flush=True)
    ok = [r for r in rows if r["relmse_mask"] <= target]
    return {"rows": rows, "best": min(ok, key=lambda r: r["example_s"]) if ok else None, "target_relmse": target}


# -------------------------------------------------------------------------------------- pipeline
def pipeline(chosen_spp: int | None, band: dict | None, views: int) -> dict:
    """paper_512.toml through dataprep's shard renderer: raw 64 spp (as it was first), the
    denoiser alone at ``chosen_spp``, and the band-adaptive setting ``band``."""
    import render_stages
    from dataprep.jobs.spec import load_job

    job = load_job(ROOT / "render_jobs" / "paper_512.toml")
    plain = dict(denoise="none", band_width=0, band_spp=0, band_denoised=False, denoise_quality="high")
    variants = {"raw 64 spp": dataclasses.replace(job.render, **{**plain, "spp": BASELINE_SPP})}
    if chosen_spp:
        variants[f"oidn {chosen_spp} spp"] = dataclasses.replace(job.render, **{**plain, "spp": chosen_spp, "denoise": "oidn"})
    if band:
        variants["band-adaptive"] = dataclasses.replace(
            job.render, spp=band["spp"], denoise="oidn", denoise_quality=band["quality"], band_width=band["band_width"],
            band_spp=band["band_spp"], band_denoised=band["band_denoised"] if band["band_width"] else False)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        folders = {"CesiumMan": ASSETS / "scans" / "CesiumMan",
                   "synthetic": write_synth_person(Path(tmp) / "synth_person", seed=0).parent}
        for label, render in variants.items():
            for name, folder in folders.items():
                row = render_stages.stage_breakdown(dataclasses.replace(job, render=render), Path(folder),
                                                    ASSETS / "hdri", views)
                s = row["per_example_s"]
                out[f"{label} / {name}"] = {**row, "examples_per_core_hour": 3600.0 / (s["wall"] * os.cpu_count())}
                print(f"  pipeline {label} / {name}: {s['wall']:.3f} s per example", flush=True)
    return out


# ---------------------------------------------------------------------------------------- report
def figure(path: Path, results: list[dict], cycles: dict | None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matplotlib.ticker import NullFormatter, ScalarFormatter

    columns = min(2, len(results))
    rows_ = -(-len(results) // columns)
    fig, axes = plt.subplots(rows_, columns, figsize=(6.0 * columns, 4.4 * rows_), squeeze=False)
    for ax in axes.ravel()[len(results):]:
        ax.set_visible(False)
    for ax, scene in zip(axes.ravel(), results):
        for method, style in (("raw", "o-"), ("oidn", "s-")):
            rows = [r for r in scene["sweep"] if r["method"] == method]
            ax.loglog([r["example_s"] for r in rows], [r["relmse_mask"] for r in rows], style,
                      label="ours, raw" if method == "raw" else "ours + OIDN (maps as guides)")
            for r in rows:
                ax.annotate(str(r["spp"]), (r["example_s"], r["relmse_mask"]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
        band = scene.get("band_chosen")
        if band:
            rows = [r for r in scene["band"] if (r["band_width"], r["band_spp"], r["quality"], r["band_denoised"]) ==
                    (band["band_width"], band["band_spp"], band["quality"], band["band_denoised"])]
            ax.loglog([r["example_s"] for r in rows], [r["relmse_mask"] for r in rows], "D-",
                      label=f"ours, band {band['band_width']} px +{band['band_spp']} spp + OIDN {band['quality']}")
            ax.loglog([r["example_s"] for r in rows], [r["relmse_covered"] for r in rows], "D:", mfc="none",
                      label="the same, over every covered pixel")
            for r in rows:
                ax.annotate(str(r["spp"]), (r["example_s"], r["relmse_mask"]), fontsize=7, xytext=(3, -9),
                            textcoords="offset points")
        if cycles and scene is results[0]:
            for (denoise, adaptive), style, label in (((True, 0.0), "^--", "Cycles + its OIDN"),
                                                      ((True, 0.01), "v--", "Cycles + OIDN, adaptive 0.01"),
                                                      ((True, 0.05), "<--", "Cycles + OIDN, adaptive 0.05"),
                                                      ((False, 0.0), "x", "Cycles raw 64 spp")):
                rows = [r for r in cycles["rows"] if r["denoise"] == denoise and r["adaptive_threshold"] == adaptive]
                ax.loglog([r["example_s"] for r in rows], [r["relmse_mask"] for r in rows], style, label=label)
        ax.axhline(scene["baseline_relmse"], color="grey", lw=0.8, ls=":", label="raw 64 spp error")
        ax.axhline(scene["baseline"]["relmse_covered"], color="grey", lw=0.8, ls="-.", label="raw 64 spp error, covered")
        ax.set_title(scene["scene"] + (" (held out)" if scene.get("held_out") else ""), fontsize=9)
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("seconds per example\n(ours: RGB + band pass + denoiser + maps; Cycles: RGB + passes, written)")
        ax.set_ylabel("relMSE vs reference, inside the mask")
        ax.grid(True, which="both", lw=0.3)
    axes[0][0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def table(rows: list[dict], keys: list[str], fmt: dict) -> str:
    lines = ["| " + " | ".join(keys) + " |", "|---" * len(keys) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt.get(k, "{}").format(r[k]) for k in keys) + " |")
    return "\n".join(lines)


FMT = {"relmse_interior": "{:.2e}", "relmse_silhouette": "{:.2e}", "psnr": "{:.2f}",
       "ssim": "{:.4f}", "rgb_s": "{:.3f}", "denoise_s": "{:.3f}", "image_s": "{:.3f}", "example_s": "{:.3f}",
       "guide_rays_over_rgb": "{:.2f}", "relmse_mask": "{:.2e}", "relmse_covered": "{:.2e}"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--reference-spp", type=int, default=4096)
    parser.add_argument("--scenes", type=int, default=4, help="the first N of the 2 scans x 2 HDRIs")
    parser.add_argument("--seeds", type=int, default=2, help="renders per spp (errors averaged, seconds their median)")
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "bench" / "denoise_cache")
    parser.add_argument("--no-cycles", action="store_true")
    parser.add_argument("--no-pipeline", action="store_true")
    parser.add_argument("--pipeline-views", type=int, default=24, help="views per scan in the pipeline comparison")
    parser.add_argument("--figure", type=Path, default=ROOT / "docs" / "images" / "denoise_error_vs_time.png")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--replot", type=Path, metavar="JSON", help="only redraw --figure from an earlier --json")
    args = parser.parse_args()
    if args.replot:
        report = json.loads(args.replot.read_text())
        if "chosen_band" in report:
            print(band_sampling.grid_table(report["scenes"], " / ".join(HELD_OUT)))
        return figure(args.figure, report["scenes"], report.get("cycles"))
    threads = os.cpu_count()
    seeds = list(range(1, args.seeds + 1))
    report = {"resolution": args.resolution, "reference_spp": args.reference_spp, "spps": SPPS, "cores": threads,
              "oidn": oidn_version(), "mitsuba": mitsuba().__version__, "scenes": []}
    with tempfile.TemporaryDirectory() as tmp:
        scenes = make_scenes(Path(tmp), args.resolution, args.scenes)
        for k, scene in enumerate(scenes):
            print(f"== {scene.name}", flush=True)
            layers, _ = render_example(scene.rs, scene.scan, scene.environment, scene.camera, Lighting(), spp=4, seed=0,
                                       example_id="warmup")
            with exr_threads(threads):
                encode_example(layers)
                scene.encode_s = statistics.median(timed(encode_example, layers)[1] for _ in range(3))
            ref = reference(scene, args.reference_spp, args.cache)
            masks = regions(ref, scene.maps["mask"][..., 0])
            rows = sweep(scene, ref, masks, seeds, threads)
            region = region_study(scene, ref, masks, seeds, threads)
            baseline = next(r for r in rows if r["method"] == "raw" and r["spp"] == BASELINE_SPP)
            match = matching_spp(rows, baseline["relmse_mask"])
            result = {"scene": scene.name, "geometry_s": scene.geometry_s, "encode_s": scene.encode_s, "sweep": rows,
                      "baseline_relmse": baseline["relmse_mask"], "baseline_rgb_s": baseline["rgb_s"],
                      "baseline": {key: baseline[key] for key in ("relmse_mask", "relmse_covered", "rgb_s")},
                      "held_out": scene.name == " / ".join(HELD_OUT),
                      "match": match, "rgb_speedup_at_match": baseline["rgb_s"] / match["image_s"] if match else None,
                      "region": region}
            print(f"  band sweep ({len(band_sampling.finishes()) * len(band_sampling.BASE_SPPS)} settings) ...", flush=True)
            result["band"] = band_sampling.sweep(scene, ref, masks, seeds, threads, errors, mean_errors)
            if k == 0:
                result["oidn_costs"] = band_sampling.oidn_costs(scene, 12, threads)
                result["crop_window"] = band_sampling.crop_window_cost(scene, 12, 120, 1)
                result["guides"] = guide_study(scene, ref, masks, seeds)
                result["quality"] = quality_study(scene, ref, masks, seeds, threads)
                result["determinism"] = determinism(scene)
            report["scenes"].append(result)
            print(table(rows, ["spp", "method", "relmse_mask", "relmse_covered", "relmse_interior", "relmse_silhouette", "psnr", "ssim",
                               "rgb_s", "denoise_s", "example_s"], FMT), flush=True)
            print(f"{scene.name}: raw {BASELINE_SPP} spp relMSE {baseline['relmse_mask']:.2e}; denoised output matches it at "
                  + (f"{match['spp']} spp: {match['image_s']:.3f} s vs {baseline['rgb_s']:.3f} s of RGB "
                     f"({result['rgb_speedup_at_match']:.2f}x)" if match else "no spp of the sweep"), flush=True)
            print(f"{scene.name}: OIDN on the covered box ({100 * region['box_fraction']:.0f}% of the frame) "
                  f"{region['box_s']:.3f} s, on the whole frame {region['full_s']:.3f} s; relMSE inside the mask "
                  f"{region['relmse_mask_box']:.3e} vs {region['relmse_mask_full']:.3e}; box vs frame "
                  f"{region['relmse_box_vs_full']:.1e}", flush=True)
        first = report["scenes"][0]
        for name in ("guides", "quality"):
            keys = ["spp", "guides", "relmse_mask", "relmse_covered", "relmse_interior", "relmse_silhouette", "psnr", "ssim",
                    "guide_rays_over_rgb"] if name == "guides" else \
                ["quality", "spp", "relmse_mask", "relmse_covered", "relmse_interior", "relmse_silhouette", "psnr", "ssim", "denoise_s"]
            print(f"\n{name} ({first['scene']}):\n" + table(first[name], keys, FMT))
        print(f"\ndeterminism: {first['determinism']}")

        def denoised(scene_result, spp):
            return next(r for r in scene_result["sweep"] if r["method"] == "oidn" and r["spp"] == spp)

        tuned = [s for s in report["scenes"] if not s["held_out"]]
        chosen = next((spp for spp in SPPS if all(denoised(s, spp)["relmse_mask"] <= s["baseline_relmse"]
                                                  for s in tuned)), None)
        report["chosen_spp"] = chosen
        ratio = [s["baseline_rgb_s"] / denoised(s, chosen)["image_s"] for s in tuned] if chosen else []
        report["rgb_speedup_at_chosen"] = ratio
        if chosen:
            print(f"\nchosen default: {chosen} spp + OIDN (the lowest spp of the sweep at which every scene's denoised "
                  f"error is at most its raw {BASELINE_SPP} spp error)")
            print(f"target: denoised RGB at equal error to raw {BASELINE_SPP} spp in <= 1/3 of its RGB seconds: "
                  f"{min(ratio):.2f}x-{max(ratio):.2f}x faster ({'met' if min(ratio) >= 3 else 'NOT met'})")

        band = band_sampling.choose(report["scenes"], " / ".join(HELD_OUT))
        report["chosen_band"] = band
        print("\n== band-adaptive sampling (error as a ratio to raw 64 spp's; bold: at most 1 on every scene it is chosen on)")
        print(band_sampling.grid_table(report["scenes"], " / ".join(HELD_OUT)))
        first_costs = first["oidn_costs"]
        print("denoiser costs (" + first["scene"] + ", 12 spp): " + ", ".join(f"{k} {v:.4f}" for k, v in first_costs.items()))
        crop = first["crop_window"]
        print(f"band pass as one ray batch {crop['batch_s']:.3f} s for {crop['band_pixels']} pixels; as crop windows "
              f"{crop['tiles']} tiles of {crop['tile']} px, {crop['crop_s_per_tile']:.2f} s each, {crop['crop_s']:.1f} s "
              f"({crop['tile_pixels'] / max(crop['band_pixels'], 1):.1f}x the pixels)")
        if band is None:
            print("no band setting of the grid reaches raw 64 spp's error inside the mask and over every covered pixel "
                  "on every scene")
        else:
            print(f"chosen: {band_sampling.label(band_sampling.row_for(first, band))} (the cheapest setting whose error inside "
                  f"the mask and over every covered pixel is at most raw {BASELINE_SPP} spp's on every scene but the held-out one)")
            for s in report["scenes"]:
                row = band_sampling.row_for(s, band)
                s["band_chosen"] = row
                s["band_rgb_speedup"] = s["baseline_rgb_s"] / row["image_s"]
                print(f"  {s['scene']}{' (held out)' if s['held_out'] else ''}: mask {row['relmse_mask'] / s['baseline']['relmse_mask']:.2f}x, "
                      f"covered {row['relmse_covered'] / s['baseline']['relmse_covered']:.2f}x raw {BASELINE_SPP}'s; "
                      f"{row['rgb_s']:.3f} + {row['band_s']:.3f} + {row['denoise_s']:.3f} s = {row['image_s']:.3f} s vs "
                      f"{s['baseline_rgb_s']:.3f} s: {s['band_rgb_speedup']:.2f}x")
            speed = [s["band_rgb_speedup"] for s in tuned]
            print(f"target: equal relMSE to raw {BASELINE_SPP} spp inside the mask and over every covered pixel at <= 1/3 of its "
                  f"RGB seconds: {min(speed):.2f}x-{max(speed):.2f}x ({'met' if min(speed) >= 3 else 'NOT met'})")
            for s, scene in zip(report["scenes"], scenes):
                ref = reference(scene, args.reference_spp, args.cache)
                images = {"raw 64 spp": shade(scene.rs, scene.camera, BASELINE_SPP, 1)}
                if chosen:
                    rgba = shade(scene.rs, scene.camera, chosen, 1)
                    guides = guides_from_maps(rgba[..., 3], scene.maps["mask"][..., 0], scene.maps["albedo_front"],
                                              scene.maps["normal_front"])
                    images[f"{chosen} spp + OIDN"] = denoise_rgba(rgba, *guides, threads=threads)
                images["chosen band + OIDN"] = band_image(scene, band, 1)
                s["distance_profile"] = band_sampling.distance_profile(scene, ref, images)
                print(f"\nrelMSE by distance from the silhouette, {s['scene']} (seed 1):\n"
                      + band_sampling.profile_table(s["distance_profile"]))

        scene0 = scenes[0]
        if not args.no_cycles and (ROOT / ".venv-blender" / "bin" / "python").exists():
            print("\n== Cycles at equal error", flush=True)
            cycles = cycles_at_equal_error(scene0, first["baseline_relmse"], args.reference_spp, args.cache)
            report["cycles"] = cycles
            best = cycles["best"]
            if best is None:
                print(f"Cycles reached raw {BASELINE_SPP} spp's error at no setting tried")
            for label, ours in (("this scene's equal-error point, denoiser alone", first["match"]),
                                (f"{chosen} spp + OIDN, the denoiser alone on every scene", denoised(first, chosen) if chosen else None),
                                ("the band-adaptive default", first.get("band_chosen"))):
                if best and ours:
                    # Cycles' time includes writing its EXR with the passes (peers.py); ours gets its encode.
                    ours = {**ours, "example_s": ours["example_s"] + scene0.encode_s}
                    speed = best["example_s"] / ours["example_s"]
                    report.setdefault("cycles_speedup", {})[label] = speed
                    what = band_sampling.label(ours) if "band_width" in ours else f"{ours['spp']} spp + OIDN"
                    print(f"target: >= 6x faster than Cycles per example at equal error ({label}): Cycles {best['spp']} spp "
                          f"(denoise {best['denoise']}, adaptive {best['adaptive_threshold']}, with its passes) "
                          f"{best['example_s']:.3f} s vs ours {what} with all maps, encoded {ours['example_s']:.3f} s: "
                          f"{speed:.2f}x ({'met' if speed >= 6 else 'NOT met'})")
        else:
            cycles = None
        if args.figure:
            figure(args.figure, report["scenes"], cycles)
            print(f"figure: {args.figure}")

    if (chosen or band) and not args.no_pipeline:
        print("\n== paper_512.toml through the shard renderer", flush=True)
        report["pipeline"] = runs = pipeline(chosen, band, args.pipeline_views)
        for name in ("CesiumMan", "synthetic"):
            before = runs[f"raw 64 spp / {name}"]
            for label in [v for v in (f"oidn {chosen} spp" if chosen else None, "band-adaptive" if band else None) if v]:
                after = runs[f"{label} / {name}"]
                gain = after["examples_per_core_hour"] / before["examples_per_core_hour"]
                s = after["per_example_s"]
                # The RGB now costs the first pass, the band pass and the denoiser.
                geometry_share = s["geometry_alone"] / (s["rgb_alone"] + s["band"] + s["denoise"])
                after["gain"], after["geometry_share"] = gain, geometry_share
                print(f"{name}, {label}: {before['examples_per_core_hour']:.0f} -> {after['examples_per_core_hour']:.0f} "
                      f"examples per core-hour ({gain:.2f}x; target >= 2.5x: {'met' if gain >= 2.5 else 'NOT met'}); geometry "
                      f"maps + mask {100 * geometry_share:.1f}% of the RGB (path tracing + band + denoiser; target <= 3%: "
                      f"{'met' if geometry_share <= 0.03 else 'NOT met'}); points {1000 * s['points']:.0f} ms, encode "
                      f"{1000 * s['encode']:.0f} ms per example")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1, default=str))


if __name__ == "__main__":
    main()
