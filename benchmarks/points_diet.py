"""The points stage on a diet: what each option saves per paper_512 example, and what it does to the labels.

    .venv/bin/python benchmarks/points_diet.py                  # ~1.5 min on 2 cores
    .venv/bin/python benchmarks/points_diet.py --views 4 --repeats 2 --json out/bench/points_diet.json

paper_512.toml's [points] (16,384 surface points, 2 x 8,192 Gaussian near points, 2,048 uniform)
on its own cameras and seeds, for CesiumMan (../shared/assets) and the synthetic person
(dataprep.synth.procedural, seed 0), in one process with nothing beside it. Milliseconds per example are
medians over views x repeats; every option is timed inside the same loop over views as today's
code, so a busy neighbour slows both alike.

- *today*: ``today_sample`` below, the per-example code of dataprep/render/points.py before this change
  (fast winding number at libigl's default accuracy 2, queries in the points' own order, 2-D
  texture gather) and ``today_npz`` (every member deflated); split into its parts for the profile.
- option 1, the winding number's ``accuracy_scale`` (smaller = faster, less exact), with and
  without the re-evaluation of the points near the 0.5 threshold (``PointSampler.winding_numbers``);
- option 2, which npz members are deflated;
- option 3, per-scan caching: what today's per-view code still recomputes from the scan (the
  bounding box, albedo arrays) and the texture gather;
- option 4, the two libigl queries per view in the points' order (today), per view in a fixed
  shuffled order (balances libigl's per-thread slices), and once for all views of the scan;
- *adopted*: ``PointSampler.sample`` + ``shards.encode_npz`` as they are now; every array is
  compared with today's, bit for bit.

Labels: inside-label flips against libigl's exact ``igl.winding_number`` (double precision, every
face, no approximation) on the scans as they are and with 4 holes (4 cm radius) cut into them,
counted in three bands: *surface* (nearest surface point closer than 0.1 mm: the label flips
across the surface itself), *hole* (|exact w - 0.5| < 0.1 farther out: near a hole the surface
does not decide inside from outside), *rest* (everything else, where a flip is a wrong label).
Target: 0 flips in *rest* for whatever is adopted.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from dataprep.inputs.hdri import discover_hdris
from dataprep.jobs.spec import load_job
from dataprep.inputs.normals import shading_normals
from dataprep.jobs.plan import make_plan
from dataprep.format.point_arrays import POINT_ARRAYS
from dataprep.render.points import (WINDING_ACCURACY, WINDING_RECHECK_ACCURACY, WINDING_RECHECK_BAND,
                             PointSampler, _barycentric, texture_lookup)
from dataprep.inputs.scans import discover_scans
from dataprep.render.scene import bounding_sphere
from dataprep.format.shards import NPZ_STORED, decode_npz, encode_npz
from dataprep.synth.procedural import write_synth_person
from dataprep.jobs.worker import _camera, _prepare

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
ACCURACIES = (1.0, 1.25, 1.5, 2.0, 3.0, 4.0)
SURFACE_BAND_M = 1e-4     # |distance to the surface| below this: the "surface" band
HOLE_BAND = 0.1           # |exact w - 0.5| below this (outside the surface band): the "hole" band
HOLES, HOLE_RADIUS_M = 4, 0.04


# --- today's code (dataprep/render/points.py and shards.encode_npz before this change), the reference ---

def texture_lookup_2d(texture, uv):
    """Today's texture lookup: the same bilinear filter, texels gathered with a 2-D fancy index."""
    h, w = texture.shape[:2]
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    c0, c1 = np.mod(x0, w), np.mod(x0 + 1, w)
    r0, r1 = np.mod(y0, h), np.mod(y0 + 1, h)
    texel = lambda r, c: texture[r, c].astype(np.float64)  # noqa: E731
    return (texel(r0, c0) * (1 - fx) + texel(r0, c1) * fx) * (1 - fy) + \
        (texel(r1, c0) * (1 - fx) + texel(r1, c1) * fx) * fy


def today_albedo(scan, face, bary):
    corners = scan.faces[face]
    if scan.texture is not None and scan.uv is not None:
        uv = np.einsum("nk,nkc->nc", bary, np.asarray(scan.uv, np.float64)[corners])
        values = texture_lookup_2d(scan.texture, uv)
    else:
        values = np.einsum("nk,nkc->nc", bary, np.asarray(scan.vertex_colors, np.float64)[corners])
    return np.clip(values[:, :3], 0.0, 1.0)


def today_sample(sampler: PointSampler, camera, settings, seed: int, parts: dict | None = None) -> dict:
    """One example's points as before this change; ``parts`` collects seconds per part."""
    clock = [time.perf_counter()]

    def lap(name):
        clock.append(time.perf_counter())
        if parts is not None:
            parts.setdefault(name, []).append(clock[-1] - clock[-2])

    s, scan = sampler.surface, sampler.scan
    drawn = sampler.draw(settings, seed)  # unchanged but for the bounding box, now cached (option 3's row)
    lap("draw")
    surface_normal = s.shading_normal(drawn["face"], drawn["bary"])
    surface_albedo = today_albedo(scan, drawn["face"], drawn["bary"])
    lap("surface normals + albedo")
    near_xyz = drawn["near_xyz"]
    near_inside = (sampler.winding.winding_number(near_xyz) > 0.5).astype(np.uint8)
    lap("winding number")
    _, near_face, closest = sampler.nearest.squared_distance(s.vertices, s.faces, near_xyz)
    lap("nearest surface")
    near_face = np.asarray(near_face, np.int64).ravel()
    near_bary = _barycentric(np.asarray(closest, np.float64), s.vertices[s.faces[near_face]])
    near_albedo = today_albedo(scan, near_face, near_bary)
    lap("near albedo")
    rotation = np.asarray(camera.cam_to_world, np.float64)[:3, :3]
    f32 = lambda a: np.ascontiguousarray(a, np.float32).reshape(-1, 3)  # noqa: E731
    out = {"surface_xyz": f32(camera.world_to_camera(drawn["surface_xyz"])),
           "surface_normal": f32(surface_normal @ rotation),
           "surface_albedo": f32(surface_albedo), "near_xyz": f32(camera.world_to_camera(near_xyz)),
           "near_inside": near_inside, "near_albedo": f32(near_albedo), "near_kind": drawn["near_kind"]}
    lap("camera frame")
    return out


def today_npz(arrays: dict) -> bytes:
    """shards.encode_npz as it was: every member deflated at the default level."""
    return encode_npz(arrays, stored=frozenset())


NPZ_OPTIONS = {"deflate all (today)": dict(stored=frozenset()), "deflate all, level 1": dict(stored=frozenset(), level=1),
               "store xyz + normals (adopted)": dict(stored=NPZ_STORED),
               "store xyz + normals, level 1": dict(stored=NPZ_STORED, level=1),
               "store all": dict(stored=frozenset(name for name, *_ in POINT_ARRAYS))}


# --- scans and views ---

def views_of(job, folder: Path, hdri_folder: Path, views: int):
    """The prepared scan and paper_512's first ``views`` cameras and seeds for it."""
    job = dataclasses.replace(job, camera=dataclasses.replace(job.camera, views_per_scan=views))
    plan = make_plan(job, discover_scans(folder.parent), discover_hdris(hdri_folder))
    source = next(s for s in plan.scans if s.folder == folder)
    tasks = [t for shard in plan.shards for t in shard.examples if t.scan_id == source.scan_id]
    scan = _prepare(job, source)
    centre, radius = bounding_sphere(scan.vertices)
    return scan, [(_camera(job, centre, radius, t), t.seed) for t in tasks]


def with_holes(scan, holes: int = HOLES, radius: float = HOLE_RADIUS_M, seed: int = 0):
    """The scan without the faces whose centroid lies within ``radius`` of ``holes`` random face centroids."""
    centroid = scan.vertices[scan.faces].mean(axis=1)
    centres = centroid[np.random.default_rng(seed).choice(len(centroid), holes, replace=False)]
    keep = (np.linalg.norm(centroid[:, None] - centres[None], axis=2) > radius).all(axis=1)
    return dataclasses.replace(scan, faces=scan.faces[keep])


# --- measurements ---

def busy_cpu_seconds() -> float | None:
    """CPU seconds the whole machine has been busy (all processes; Linux /proc/stat), else None."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")  # minus idle and iowait


def ms(xs) -> float:
    return 1000 * statistics.median(xs)


def timed(store: dict, name: str, fn, *args):
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn(*args)
    store.setdefault(name, []).append(time.perf_counter() - wall)
    store.setdefault(name + " (cpu)", []).append(time.process_time() - cpu)
    return result


def cost(scan, views, settings, repeats: int) -> dict:
    """Milliseconds per example of today's parts and of every option, and the adopted output's identity."""
    sampler = PointSampler(scan, shading_normals(scan.vertices, scan.faces))
    parts, t, identical, sizes = {}, {}, {}, {}
    drawn = [sampler.draw(settings, seed) for _, seed in views]
    every = np.concatenate([d["near_xyz"] for d in drawn])
    s = sampler.surface
    for _ in range(repeats):
        # Option 4 batched: both queries once for every view of the scan (per example = / len(views)).
        wall, cpu = time.perf_counter(), time.process_time()
        sampler.winding_numbers(every)
        sampler.nearest_surface(every)
        t.setdefault("queries: all views in one call", []).append((time.perf_counter() - wall) / len(views))
        t.setdefault("queries: all views in one call (cpu)", []).append((time.process_time() - cpu) / len(views))
        for (camera, seed), d in zip(views, drawn):
            q = d["near_xyz"]
            old = timed(t, "today: points", today_sample, sampler, camera, settings, seed, parts)
            new = timed(t, "adopted: points", sampler.sample, camera, settings, seed)
            old_bytes = timed(t, "today: npz", today_npz, old)
            new_bytes = timed(t, "adopted: npz", encode_npz, new)
            for name in old:
                identical[name] = identical.get(name, True) and np.array_equal(old[name], new[name])
            identical["npz decodes equal"] = identical.get("npz decodes equal", True) and all(
                np.array_equal(a, b) for a, b in zip(decode_npz(old_bytes).values(), decode_npz(new_bytes).values()))
            # Option 1: the winding number alone at each accuracy, and the adopted one (with the re-check).
            for a in ACCURACIES:
                timed(t, f"winding a={a:g}", sampler.winding.winding_number, q, a)
            timed(t, f"winding a={WINDING_ACCURACY:g} + re-check (adopted)", sampler.winding_numbers, q)
            # Option 2: npz encodings (encode and decode time, bytes).
            for label, options in NPZ_OPTIONS.items():
                data = timed(t, f"npz {label}", lambda: encode_npz(new, **options))
                timed(t, f"npz {label} decode", decode_npz, data)
                sizes[label] = len(data)
            # Option 3: per-scan work today's code redid per view, and the texture gather.
            timed(t, "per view: bounding box", lambda: (s.vertices.min(axis=0), s.vertices.max(axis=0)))
            if scan.vertex_colors is not None:
                timed(t, "per view: vertex colours to float64", np.asarray, scan.vertex_colors, np.float64)
            if s.texture is not None:
                face, bary = d["face"], d["bary"]
                uv = np.einsum("nk,nkc->nc", bary, s.uv[s.faces[face]])
                timed(t, "texture gather: 2-D index (today)", texture_lookup_2d, s.texture, uv)
                timed(t, "texture gather: flat index (adopted)", texture_lookup, s.texture, uv)
            # Option 4 per view: the two queries in the points' order (today) and shuffled (adopted).
            timed(t, "queries: per view, points' order",
                  lambda: (sampler.winding.winding_number(q, WINDING_ACCURACY),
                           sampler.nearest.squared_distance(s.vertices, s.faces, q)))
            timed(t, "queries: per view, shuffled order",
                  lambda: (sampler.winding_numbers(q), sampler.nearest_surface(q)))
    return {"faces": len(scan.faces), "views": len(views), "repeats": repeats,
            "today_parts_ms": {k: ms(v) for k, v in parts.items()},
            "ms": {k: ms(v) for k, v in t.items()}, "npz_bytes": sizes, "identical": identical}


def flips(scan, views, settings) -> dict:
    """Inside-label flips against the exact winding number, per labelling and band, over the views."""
    import igl

    sampler = PointSampler(scan)
    s = sampler.surface
    labellings = {f"a={a:g}": (lambda q, a=a: sampler.winding.winding_number(q, a)) for a in ACCURACIES}
    labellings["adopted"] = sampler.winding_numbers
    counts = {name: {"surface": 0, "hole": 0, "rest": 0} for name in labellings}
    worst = {name: 0.0 for name in labellings}
    bands = {"surface": 0, "hole": 0, "rest": 0}
    rechecked = []
    for _, seed in views:
        q = sampler.draw(settings, seed)["near_xyz"]
        exact = igl.winding_number(s.vertices, s.faces, q)
        distance = np.sqrt(sampler.nearest_surface(q)[0])
        surface = distance < SURFACE_BAND_M
        hole = ~surface & (np.abs(exact - 0.5) < HOLE_BAND)
        rest = ~surface & ~hole
        for band, where in (("surface", surface), ("hole", hole), ("rest", rest)):
            bands[band] += int(where.sum())
        for name, label in labellings.items():
            w = label(q)
            flip = (w > 0.5) != (exact > 0.5)
            for band, where in (("surface", surface), ("hole", hole), ("rest", rest)):
                counts[name][band] += int((flip & where).sum())
            worst[name] = max(worst[name], float(np.abs(w - exact)[~surface].max()))
        coarse = sampler.winding.winding_number(q, WINDING_ACCURACY)
        rechecked.append(int((np.abs(coarse - 0.5) < WINDING_RECHECK_BAND).sum()))
    return {"faces": len(s.faces), "points": sum(bands.values()), "bands": bands, "flips": counts,
            "max_abs_error_off_surface": worst, "rechecked_per_example": statistics.mean(rechecked)}


# --- report ---

def markdown(rows: dict) -> str:
    names = list(rows)
    head = "| option | " + " | ".join(f"{n} ms" for n in names) + " |\n|---" + "|---" * len(names) + "|"
    lines = [head]

    def row(label, key, cpu=False):
        cells = [rows[n]["cost"]["ms"].get(key) for n in names]
        if cpu:
            cells = [f"{c:.1f} (cpu {rows[n]['cost']['ms'][key + ' (cpu)']:.1f})" if c is not None else "-"
                     for n, c in zip(names, cells)]
        else:
            cells = [f"{c:.1f}" if c is not None else "-" for c in cells]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    for part in rows[names[0]]["cost"]["today_parts_ms"]:
        lines.append(f"| today, part: {part} | " + " | ".join(f"{rows[n]['cost']['today_parts_ms'][part]:.1f}"
                                                          for n in names) + " |")
    row("**today: points**", "today: points", cpu=True)
    row("**today: npz**", "today: npz", cpu=True)
    for a in ACCURACIES:
        row(f"1. winding number, accuracy_scale {a:g}" + (" (today)" if a == 2.0 else ""), f"winding a={a:g}")
    row(f"1. winding number, {WINDING_ACCURACY:g} + re-check within {WINDING_RECHECK_BAND:g} at "
        f"{WINDING_RECHECK_ACCURACY:g}, shuffled order (adopted)", f"winding a={WINDING_ACCURACY:g} + re-check (adopted)")
    for label in NPZ_OPTIONS:
        cells = [f"{rows[n]['cost']['ms'][f'npz {label}']:.1f} (decode {rows[n]['cost']['ms'][f'npz {label} decode']:.1f}, "
                 f"{rows[n]['cost']['npz_bytes'][label] / 1000:,.0f} kB)" for n in names]
        lines.append(f"| 2. npz: {label} | " + " | ".join(cells) + " |")
    for key in ("per view: bounding box", "per view: vertex colours to float64",
                "texture gather: 2-D index (today)", "texture gather: flat index (adopted)"):
        if any(key in rows[n]["cost"]["ms"] for n in names):
            row(f"3. {key}", key)
    for key in ("queries: per view, points' order", "queries: per view, shuffled order", "queries: all views in one call"):
        row(f"4. winding + nearest, {key.removeprefix('queries: ')}", key, cpu=True)
    row("**adopted: points**", "adopted: points", cpu=True)
    row("**adopted: npz**", "adopted: npz", cpu=True)
    lines.append("\n(milliseconds per paper_512 example, medians over views x repeats; cpu = process CPU time, "
                 "both cores; option 1 in the points' order unless named; option 4 at the adopted accuracy)")

    lines.append("\n| scan | points | surface / hole / rest | labelling | flips surface | flips hole | flips rest | "
                 "max abs(w - exact) off the surface |\n|---|---|---|---|---|---|---|---|")
    for n in names:
        for variant, f in rows[n]["flips"].items():
            b = f["bands"]
            for label, c in f["flips"].items():
                lines.append(f"| {n} {variant} ({f['faces']:,} faces) | {f['points']:,} | {b['surface']:,} / {b['hole']:,} / "
                             f"{b['rest']:,} | {label} | {c['surface']} | {c['hole']} | {c['rest']} | "
                             f"{f['max_abs_error_off_surface'][label]:.2g} |")
    return "\n".join(lines)


def verdicts(rows: dict) -> list[str]:
    lines = []
    for n, r in rows.items():
        m = r["cost"]["ms"]
        before, after = m["today: points"] + m["today: npz"], m["adopted: points"] + m["adopted: npz"]
        cpu_before = m["today: points (cpu)"] + m["today: npz (cpu)"]
        cpu_after = m["adopted: points (cpu)"] + m["adopted: npz (cpu)"]
        lines.append(f"{n}: points + npz {before:.0f} -> {after:.0f} ms per example ({100 * (after / before - 1):+.0f}%), "
                     f"CPU {cpu_before:.0f} -> {cpu_after:.0f} ms ({100 * (cpu_after / cpu_before - 1):+.0f}%); "
                     f"target: fewer: {'met' if after < before and cpu_after < cpu_before else 'NOT met'}")
        same = [k for k, v in r["cost"]["identical"].items() if v]
        differ = [k for k, v in r["cost"]["identical"].items() if not v]
        lines.append(f"{n}: adopted vs today bit-identical: {', '.join(same)}"
                     + (f"; differ: {', '.join(differ)}" if differ else "")
                     + f" (target: all but near_inside, which may only move towards exact: "
                       f"{'met' if set(differ) <= {'near_inside'} else 'NOT met'})")
        for variant, f in r["flips"].items():
            c = f["flips"]["adopted"]
            lines.append(f"{n} {variant}: adopted labels flip {c['rest']} of {f['bands']['rest']:,} points outside the bands "
                         f"against exact (target 0: {'met' if c['rest'] == 0 else 'NOT met'}); {c['hole']} in the hole band, "
                         f"{c['surface']} in the surface band; today (a=2): "
                         + ", ".join(f"{band} {k}" for band, k in f["flips"]["a=2"].items())
                         + f"; {f['rechecked_per_example']:.0f} points re-checked per example")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--job", type=Path, default=ROOT / "render_jobs" / "paper_512.toml")
    parser.add_argument("--scans", nargs="+", default=["CesiumMan", "synthetic"],
                        help="'synthetic' (dataprep.synth.procedural, seed 0) or a folder name under ../shared/assets/scans")
    parser.add_argument("--hdri", type=Path, default=ASSETS / "hdri")
    parser.add_argument("--views", type=int, default=8, help="views per scan, timed and label-checked")
    parser.add_argument("--repeats", type=int, default=3, help="timing passes over the views")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    job = load_job(args.job)
    rows, scans = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scans:
            folder = ASSETS / "scans" / name if name != "synthetic" else write_synth_person(
                Path(tmp) / "synth_person", seed=0).parent
            scans[name] = views_of(job, Path(folder), args.hdri, args.views)
    # All timings first, then the (slow, untimed) label checks; the CPU time other processes took
    # meanwhile says whether the timings had the 2 cores to themselves.
    busy, own, wall = busy_cpu_seconds(), time.process_time(), time.perf_counter()
    for name, (scan, views) in scans.items():
        rows[name] = {"cost": cost(scan, views, job.points, args.repeats)}
        print(f"{name}: {len(scan.faces):,} faces, {len(views)} views timed", flush=True)
    if busy is not None:
        rows["others_cpu_share_during_timings"] = max(0.0, (busy_cpu_seconds() - busy) - (time.process_time() - own)) / (
            time.perf_counter() - wall)
    for name, (scan, views) in scans.items():
        rows[name]["flips"] = {"as is": flips(scan, views, job.points),
                               f"{HOLES} holes": flips(with_holes(scan), views, job.points)}
    results = {k: v for k, v in rows.items() if k in scans}
    print(markdown(results))
    print()
    print("\n".join(verdicts(results)))
    if "others_cpu_share_during_timings" in rows:
        share = rows["others_cpu_share_during_timings"]
        print(f"other processes used {100 * share:.0f}% of one core during the timings "
              f"({'quiet' if share < 0.1 else 'NOT quiet: the timings shared the cores, run again'})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
