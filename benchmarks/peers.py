"""Our pipeline against its peers: Blender Cycles (BlenderProc's renderer) and trimesh + embreex rays.

    .venv/bin/python benchmarks/peers.py                  # CesiumMan, studio_small_03, 512x512, 64 spp
    .venv/bin/python benchmarks/peers.py --resolution 256 --spp 16 --repeats 2 --json out/peers.json
    .venv/bin/python benchmarks/peers.py --check          # do both renderers see the same scene?

Measures, at one camera and the same spp, the seconds per example of
- ours: render_example (shaded RGB + mask + six geometry maps) and the shaded RGB alone, scene built
  once and kernels compiled by an untimed first example (as in a real job, one scene per scan);
- Cycles (CPU, bpy in .venv-blender, see scripts/setup_blender.sh): RGB alone, and RGB plus the
  normal / depth / diffuse-colour passes BlenderProc would add (front side only; Cycles has no
  back maps), through benchmarks/cycles_render.py in a subprocess;
- the geometry maps by trimesh + embreex (what PIFu/ICON-style scripts use) against our observe();
plus each renderer's per-pixel noise std and mean radiance inside the common mask. --check renders
a furnace (albedo 0.5 under radiance 1) and a directional HDRI with both renderers.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from dataprep.render.example import Lighting, render_example
from dataprep.inputs.hdri import load_environment
from dataprep.inputs.normals import shading_normals
from dataprep.render.observe import observe
from dataprep.render.points import texture_lookup
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.render.shade import shade
from dataprep.render.timing import Timings
from dataprep.variant import mitsuba
from dataprep.inputs.prepare import prepare_scan
from dataprep.render.views import ViewSettings, camera_for

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
BLENDER_PYTHON = ROOT / ".venv-blender" / "bin" / "python"
CYCLES_SCRIPT = ROOT / "benchmarks" / "cycles_render.py"
MAX_DEPTH = 8  # dataprep.render.scene.build_scene's default path length
TARGET_SPEEDUP = 3.5


# ---------------------------------------------------------------------------------------- Cycles
def write_job(tmp: Path, scan, camera, environment, rotation_deg: float, scale: float, spp: int,
              seeds: list[int], passes: bool, name: str, constant_radiance: float | None = None) -> Path:
    """The job for cycles_render.py: our scene as arrays, so Blender gets exactly what Mitsuba gets."""
    # Our shading normals on our crease-split mesh (dataprep/inputs/normals.py), as Mitsuba gets them.
    normals = shading_normals(scan.vertices, scan.faces)
    scan = normals.split(scan)
    arrays = {"vertices": scan.vertices, "faces": scan.faces, "normals": normals.normals}
    if scan.texture is not None:
        arrays["uv"] = scan.uv
        np.save(tmp / "texture.npy", np.asarray(scan.texture, np.float32))
    else:
        arrays["vertex_colors"] = scan.vertex_colors
    np.savez(tmp / "mesh.npz", **arrays)
    if environment is not None:
        np.save(tmp / "hdri.npy", np.asarray(environment.radiance, np.float32))
    job = {"mesh": str(tmp / "mesh.npz"), "texture": str(tmp / "texture.npy") if scan.texture is not None else None,
           "hdri": str(tmp / "hdri.npy") if environment is not None else None, "constant_radiance": constant_radiance,
           "hdri_rotation_deg": rotation_deg, "hdri_scale": scale,
           "resolution": camera.width, "fov_x_deg": float(np.degrees(2 * np.arctan(camera.width / 2 / camera.K[0, 0]))),
           "principal_point": [float(camera.K[0, 2]), float(camera.K[1, 2])], "cam_to_world": camera.cam_to_world.tolist(),
           "spp": spp, "max_depth": MAX_DEPTH, "threads": os.cpu_count(), "seeds": seeds, "passes": passes,
           "output": str(tmp / name)}
    path = tmp / f"{name}.json"
    path.write_text(json.dumps(job))
    return path


def read_exr(path: str) -> dict[str, np.ndarray]:
    """A Blender multilayer EXR -> {pass name: (H, W, C)}; channels named ViewLayer.<pass>.<C>."""
    import OpenEXR

    with OpenEXR.File(path, separate_channels=True) as exr:  # Blender 5 writes one part per pass
        channels = {name: np.asarray(ch.pixels, np.float32) for part in exr.parts for name, ch in part.channels.items()}
    passes: dict[str, list] = {}
    for name in sorted(channels, key=lambda n: ("RGBAXYZ".find(n[-1]), n)):
        passes.setdefault(name.split(".")[-2], []).append(channels[name])
    return {k: np.stack(v, axis=-1) for k, v in passes.items()}


def run_cycles(job: Path) -> tuple[dict, list[dict]]:
    result = subprocess.run([str(BLENDER_PYTHON), str(CYCLES_SCRIPT), str(job)], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"cycles_render.py failed:\n{result.stderr[-3000:]}")
    report = json.loads([line for line in result.stdout.splitlines() if line.startswith("{")][-1])
    return report, [read_exr(f) for f in report["files"]]


# ---------------------------------------------------------------------------------------- images
def noise_std(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Per-pixel noise std from two independent renders: Var(a - b) = 2 sigma^2."""
    return float(np.sqrt(np.mean((a[mask, :3] - b[mask, :3]) ** 2) / 2))


def interior(*alphas: np.ndarray) -> np.ndarray:
    """Pixels fully covered in every render: silhouette pixels are mixed and filter-dependent."""
    return np.logical_and.reduce([a[..., 0] > 0.999 for a in alphas])


# -------------------------------------------------------------------------------- trimesh+embree
class EmbreeMaps:
    """Mask and the six observation maps, computed like observe() but with trimesh + embreex rays."""

    def __init__(self, scan):
        import trimesh

        if not trimesh.ray.has_embree:
            raise RuntimeError("trimesh has no embreex: .venv/bin/pip install embreex (or -e '.[bench]')")
        self.scan = scan
        self.mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)  # keep our vertex order
        self.shading = shading_normals(scan.vertices, scan.faces)
        self.centre, self.radius = bounding_sphere(scan.vertices)

    def build(self) -> float:
        """The embree BVH is built on the first query; time it apart, as our scene build is."""
        start = time.perf_counter()
        self.mesh.ray.intersects_any(np.zeros((1, 3)), np.ones((1, 3)))
        return time.perf_counter() - start

    def _hits(self, origins, directions):
        import trimesh

        tri, ray, position = self.mesh.ray.intersects_id(origins, directions, multiple_hits=False,
                                                         return_locations=True)
        bary = trimesh.triangles.points_to_barycentric(self.mesh.triangles[tri], position)
        corners = self.scan.faces[tri]
        normal = np.einsum("nk,nkc->nc", bary, self.shading.normals[self.shading.faces[tri]])
        if self.scan.texture is not None:
            colour = texture_lookup(self.scan.texture, np.einsum("nk,nkc->nc", bary, self.scan.uv[corners]))
        else:
            colour = np.einsum("nk,nkc->nc", bary, self.scan.vertex_colors[corners])
        return ray, position, normal, colour

    def observe(self, camera, timings: Timings) -> dict[str, np.ndarray]:
        h, w = camera.height, camera.width
        origins, directions = camera.pixel_rays()
        far = np.linalg.norm(origins - self.centre, axis=1) + self.radius * 1.01 + 1e-3  # as observe()
        front = timings.measure("front_maps", self._hits, origins, directions)
        back = timings.measure("back_maps", self._hits, origins + directions * far[:, None], -directions)
        mask = np.zeros(h * w, bool)
        mask[front[0]] = True
        maps = {"mask": mask.astype(np.float32).reshape(h, w, 1)}
        rotation = camera.cam_to_world[:3, :3]
        for side, (ray, position, normal, colour) in (("front", front), ("back", back)):
            keep = mask[ray]
            ray, position, normal, colour = ray[keep], position[keep], normal[keep], colour[keep]
            n_cam = normal @ rotation
            n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-12)
            for name, values in (("albedo", np.clip(colour, 0, 1)), ("normal", n_cam),
                                 ("depth", camera.world_to_camera(position)[:, 2:3])):
                full = np.zeros((h * w, values.shape[1]))
                full[ray] = values
                maps[f"{name}_{side}"] = full.reshape(h, w, -1)
        return maps


# ------------------------------------------------------------------------------------------ runs
def time_ours(rs, scan, environment, camera, lighting, spp, repeats):
    # The first example compiles the kernels (paid once per process, not per example): timed apart.
    start = time.perf_counter()
    render_example(rs, scan, environment, camera, lighting, spp=spp, seed=100, example_id="warmup")
    first_s = time.perf_counter() - start
    example_s, rgb_s, rgbs = [], [], []
    for seed in range(repeats):
        start = time.perf_counter()
        layers, _ = render_example(rs, scan, environment, camera, lighting, spp=spp, seed=seed, example_id="bench")
        example_s.append(time.perf_counter() - start)
        rgbs.append(layers["rgb"])
        start = time.perf_counter()
        shade(rs, camera, spp, seed)
        rgb_s.append(time.perf_counter() - start)
    return first_s, statistics.median(example_s), statistics.median(rgb_s), rgbs, layers


def compare_geometry(rs, scan, camera, repeats: int) -> dict:
    embree = EmbreeMaps(scan)
    bvh_s = embree.build()
    observe(rs, camera)  # compiles the intersection kernels: untimed
    embree.observe(camera, Timings())  # first call warms numpy/trimesh caches (face normals, triangles)

    def timed(fn, *args):
        timings = Timings()
        start = time.perf_counter()
        maps = fn(*args, timings)
        timings.seconds["total"] = time.perf_counter() - start  # observe()'s own pass names may change
        return maps, timings

    runs = [(timed(observe, rs, camera), timed(embree.observe, camera)) for _ in range(repeats)]
    (ours, _), (theirs, _) = runs[-1]
    ours_t, theirs_t = [r[0][1] for r in runs], [r[1][1] for r in runs]
    both = (ours["mask"][..., 0] > 0) & (theirs["mask"][..., 0] > 0)
    med = lambda ts, k: 1e3 * statistics.median(t.seconds[k] for t in ts)  # noqa: E731
    back_both = both & (ours["depth_back"][..., 0] > 0) & (theirs["depth_back"][..., 0] > 0)
    return {
        "embree_bvh_build_ms": 1e3 * bvh_s,
        "ours_ms": {k: med(ours_t, k) for k in ours_t[0].seconds},
        "trimesh_embreex_ms": {k: med(theirs_t, k) for k in theirs_t[0].seconds},
        "mask_agreement": float(np.mean(ours["mask"] == theirs["mask"])),
        "median_abs_depth_diff_front": float(np.median(np.abs(ours["depth_front"] - theirs["depth_front"])[both])),
        "median_abs_depth_diff_back": float(np.median(np.abs(ours["depth_back"] - theirs["depth_back"])[back_both])),
        "max_abs_albedo_diff_front": float(np.abs(ours["albedo_front"] - theirs["albedo_front"])[both].max()),
    }


def compare_passes(ours: dict, cycles: dict, camera, mask: np.ndarray) -> dict:
    """Cycles' passes against our maps inside the interior: is it the same scene and camera?"""
    # Cycles' normal pass is in Blender's Z-up world: back to ours (inverse of cycles_render.Y_UP_TO_Z_UP).
    normal_world = cycles["Normal"] @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    normal_cam = normal_world @ camera.cam_to_world[:3, :3]
    normal_cam /= np.maximum(np.linalg.norm(normal_cam, axis=-1, keepdims=True), 1e-12)
    cos = np.clip((normal_cam * ours["normal_front"]).sum(-1), -1, 1)
    return {"median_abs_depth_diff": float(np.median(np.abs(cycles["Depth"][..., 0] - ours["depth_front"][..., 0])[mask])),
            "median_normal_angle_deg": float(np.degrees(np.median(np.arccos(cos[mask])))),
            "median_abs_albedo_diff": float(np.median(np.abs(cycles["Diffuse Color"] - ours["albedo_front"])[mask]))}


def mean_radiance(rgb: np.ndarray, mask: np.ndarray) -> float:
    return float(rgb[mask, :3].mean())


def check(scan, radius, settings, hdri: Path) -> None:
    """Both renderers on a furnace and on a directional HDRI, low resolution: means should agree."""
    settings = dataclasses.replace(settings, resolution=128)
    camera = camera_for(radius, 0.0, settings)
    grey = dataclasses.replace(scan, texture=np.full((4, 4, 3), 0.5, np.float32))
    environment = load_environment(hdri)
    cases = [("furnace: albedo 0.5, radiance 1", grey, None, 0.0), (f"{hdri.stem}, rotation 0", scan, environment, 0.0),
             (f"{hdri.stem}, rotation 90", scan, environment, 90.0)]
    print(f"| case | ours mean RGB | Cycles mean RGB | ratio | ours left/right | Cycles left/right |\n|{'---|' * 6}")
    for name, case_scan, env, rotation in cases:
        rs = build_scene(case_scan, camera, env, constant_radiance=None if env else 1.0)
        scale = env.scale_for(0.0) if env else 1.0
        if env:
            rs.set_environment(rotation, scale)
        ours = shade(rs, camera, settings.spp, 0)
        with tempfile.TemporaryDirectory() as tmp:
            job = write_job(Path(tmp), case_scan, camera, env, rotation, scale, settings.spp, [0], False, "check",
                            constant_radiance=None if env else 1.0)
            cycles = run_cycles(job)[1][0]["Combined"]
        mask = interior(ours[..., 3:], cycles[..., 3:])
        half = np.arange(camera.width)[None, :] < camera.width // 2
        means = [ours[mask, :3].mean(0), cycles[mask, :3].mean(0)]
        sides = [f"{img[mask & half, :3].mean():.3f}/{img[mask & ~half, :3].mean():.3f}" for img in (ours, cycles)]
        fmt = lambda m: " ".join(f"{v:.3f}" for v in m)  # noqa: E731
        print(f"| {name} | {fmt(means[0])} | {fmt(means[1])} | {means[1].mean() / means[0].mean():.3f} | "
              f"{sides[0]} | {sides[1]} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scan", type=Path, default=ASSETS / "scans" / "CesiumMan" / "CesiumMan.glb")
    parser.add_argument("--hdri", type=Path, default=ASSETS / "hdri" / "studio_small_03_1k.hdr")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3, help="timed examples/renders after the untimed first")
    parser.add_argument("--yaw", type=float, default=0.0)
    parser.add_argument("--json", type=Path, help="write every number here")
    parser.add_argument("--check", action="store_true", help="furnace and directional-HDRI agreement only")
    args = parser.parse_args()

    mi = mitsuba()
    scan = prepare_scan(args.scan)
    settings = ViewSettings(resolution=args.resolution, spp=args.spp)
    _, radius = bounding_sphere(scan.vertices)
    if args.check:
        return check(scan, radius, settings, ASSETS / "hdri" / "potsdamer_platz_1k.hdr")
    environment = load_environment(args.hdri)
    camera = camera_for(radius, args.yaw, settings)
    lighting = Lighting(rotation_deg=0.0, ev=0.0)
    scale = environment.scale_for(lighting.ev)
    start = time.perf_counter()
    rs = build_scene(scan, camera, environment)
    report = {"scan": str(args.scan), "hdri": str(args.hdri), "faces": int(len(scan.faces)),
              "resolution": args.resolution, "spp": args.spp, "repeats": args.repeats, "cores": os.cpu_count(),
              "mitsuba": f"{mi.__version__} {mi.variant()}", "ours_scene_build_s": time.perf_counter() - start}
    first_s, example_s, rgb_s, ours_rgbs, ours_layers = time_ours(rs, scan, environment, camera, lighting, args.spp,
                                                         max(args.repeats, 2))
    report["ours"] = {"first_example_s": first_s, "example_s": example_s, "rgb_s": rgb_s}

    cycles = {}
    if BLENDER_PYTHON.exists():
        with tempfile.TemporaryDirectory() as tmp:
            for label, passes in (("rgb", False), ("passes", True)):
                job = write_job(Path(tmp), scan, camera, environment, lighting.rotation_deg, scale, args.spp,
                                list(range(max(args.repeats, 1) + 1)), passes, label)
                cycles[label] = run_cycles(job)
        report["cycles"] = {label: {k: v for k, v in info.items() if k != "files"} for label, (info, _) in cycles.items()}
    else:
        print(f"Cycles skipped: {BLENDER_PYTHON} not found; install it with `bash scripts/setup_blender.sh`")

    alphas = [ours_rgbs[0][..., 3:]] + [img["Combined"][..., 3:] for _, imgs in cycles.values() for img in imgs[:2]]
    mask = interior(*alphas) & (ours_layers["mask"][..., 0] > 0)
    ours_noise, ours_mean = noise_std(ours_rgbs[0], ours_rgbs[1], mask), mean_radiance(ours_rgbs[0], mask)
    rows = [("ours (Mitsuba)", "RGB + mask + 6 maps (front+back)", example_s, ours_noise, ours_mean),
            ("ours (Mitsuba)", "RGB", rgb_s, ours_noise, ours_mean)]
    if cycles:
        for label, outputs in (("passes", "RGB + normal/depth/diffuse-colour passes (front only)"), ("rgb", "RGB")):
            info, imgs = cycles[label]
            rgb0, rgb1 = imgs[0]["Combined"], imgs[1]["Combined"]
            report["cycles"][label].update(noise_std=noise_std(rgb0, rgb1, mask), mean_radiance=mean_radiance(rgb0, mask))
            rows.append((f"Cycles {info['blender']} CPU", outputs, info["median_later_render_s"],
                         report["cycles"][label]["noise_std"], report["cycles"][label]["mean_radiance"]))
        report["cycles_passes_vs_ours"] = compare_passes(ours_layers, cycles["passes"][1][0], camera, mask)
        report["mask_agreement_cycles_vs_ours"] = float(np.mean((cycles["rgb"][1][0]["Combined"][..., 3] > 0.5)
                                                                == (ours_layers["mask"][..., 0] > 0)))
    report["noise_std_ours"], report["mean_radiance_ours"] = ours_noise, ours_mean
    report["geometry"] = compare_geometry(rs, scan, camera, max(args.repeats, 3))

    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    print(f"\n{args.scan.name}, {len(scan.faces)} faces, {args.hdri.name}, {args.resolution}x{args.resolution}, "
          f"{args.spp} spp, max depth {MAX_DEPTH}, {os.cpu_count()} CPU threads, medians of {args.repeats}\n")
    print("| renderer | outputs | s / example | noise std | mean radiance |\n|---|---|---|---|---|")
    for name, outputs, seconds, noise, mean in rows:
        print(f"| {name} | {outputs} | {seconds:.3f} | {fmt(noise, '.4f')} | {fmt(mean, '.4f')} |")
    print(f"ours: scene build {report['ours_scene_build_s']:.2f} s, first example (kernel compile) {first_s:.2f} s, "
          f"later examples {example_s:.2f} s")
    if cycles:
        for label, info in report["cycles"].items():
            print(f"Cycles {label}: setup {info['setup_s']:.2f} s (+ bpy import {info['import_s']:.2f} s), "
                  f"first render (sync, BVH) {info['first_render_s']:.2f} s, later renders "
                  f"{info['median_later_render_s']:.2f} s (persistent data {info['persistent_data']})")
        p = report["cycles_passes_vs_ours"]
        print(f"Cycles / ours mean radiance {report['cycles']['rgb']['mean_radiance'] / ours_mean:.3f}; masks agree "
              f"on {100 * report['mask_agreement_cycles_vs_ours']:.2f}% of pixels; Cycles passes vs our maps (interior): "
              f"depth {p['median_abs_depth_diff']:.2g}, normal {p['median_normal_angle_deg']:.2g} deg, "
              f"albedo {p['median_abs_albedo_diff']:.2g} (medians)")
        speedup = report["cycles"]["passes"]["median_later_render_s"] / example_s
        rgb_speedup = report["cycles"]["rgb"]["median_later_render_s"] / rgb_s
        report.update(speedup_same_outputs=speedup, speedup_rgb_only=rgb_speedup)
        print(f"\nours vs Cycles (same outputs, same spp): {speedup:.1f}x (target >= {TARGET_SPEEDUP}x): "
              f"{'met' if speedup >= TARGET_SPEEDUP else 'not met'}   [RGB only: {rgb_speedup:.1f}x]")
        # Cycles' quasi-random samples are less noisy per sample than our independent sampler; if noise
        # went as 1 / sqrt(spp) (roughly: QMC converges faster), equal noise would need this many samples.
        noise_ratio = report["cycles"]["passes"]["noise_std"] / ours_noise
        report["speedup_equal_noise_estimate"] = speedup * noise_ratio ** 2
        print(f"equal-noise estimate: Cycles' noise is {noise_ratio:.2f}x ours at {args.spp} spp, so it would match our "
              f"noise with ~{noise_ratio ** 2 * args.spp:.0f} spp: ours vs Cycles at equal noise ~"
              f"{report['speedup_equal_noise_estimate']:.1f}x")
    g = report["geometry"]
    ours_ms, theirs_ms = g["ours_ms"], g["trimesh_embreex_ms"]
    passes = ", ".join(f"{k} {v:.1f}" for k, v in ours_ms.items() if k != "total")
    print(f"geometry (mask + 6 maps, first call excluded): ours {ours_ms['total']:.1f} ms ({passes}) vs "
          f"trimesh+embreex {theirs_ms['total']:.1f} ms (front {theirs_ms['front_maps']:.1f}, back "
          f"{theirs_ms['back_maps']:.1f}; BVH build {g['embree_bvh_build_ms']:.0f} ms apart): "
          f"{theirs_ms['total'] / ours_ms['total']:.1f}x; masks agree on {100 * g['mask_agreement']:.3f}%, "
          f"median |depth diff| front {g['median_abs_depth_diff_front']:.1g} / back {g['median_abs_depth_diff_back']:.1g}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
