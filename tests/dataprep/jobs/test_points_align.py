"""An example's .npz point samples lie in that example's camera frame and agree with its own maps
(issue 13, item 2), checked on a rendered sphere through the whole pipeline (`dataprep render`).

Oracle: the pinhole projection of docs/format.md written here (u = fx x / z + cx, pixel centres at
integers, +y down). A sphere is convex, so every surface point is the front or the back hit of the
ray through it: at its pixel, its camera z must equal depth_front or depth_back (up to the depth
change across one pixel), and its albedo and normal must match that side's maps; a near point is
inside exactly when its z lies between the two depths of its pixel. Controls that fail the same
checks: the points taken in the world frame, and the projection with v flipped (which keeps the
sphere's depths but not its normals or its colour gradient)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import trimesh

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.format.shards import read_shard
from dataprep.synth.procedural import write_synth_hdri
from dataprep.checks.verify import verify_dataset

ROOT = Path(__file__).resolve().parents[3]
RES = 64


@pytest.fixture(scope="module")
def examples(tmp_path_factory) -> list:
    base = tmp_path_factory.mktemp("align")
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    # A colour gradient over the sphere (sRGB 8-bit vertex colours): red along +x, green along +y.
    v = (mesh.vertices - mesh.vertices.min(0)) / np.ptp(mesh.vertices, axis=0)
    colours = np.column_stack([40 + 200 * v[:, 0], 40 + 200 * v[:, 1], np.full(len(v), 120), np.full(len(v), 255)])
    mesh.visual.vertex_colors = colours.astype(np.uint8)
    (base / "scans" / "ball").mkdir(parents=True)
    mesh.export(base / "scans" / "ball" / "ball.ply")
    write_synth_hdri(base / "hdri" / "sky.exr", seed=0)
    job = load_job(ROOT / "render_jobs" / "ci_tiny.toml")
    job = dataclasses.replace(job, image=dataclasses.replace(job.image, resolution=RES),
                              camera=dataclasses.replace(job.camera, pitch_jitter_deg=20.0, yaw_jitter_deg=30.0))
    summary = run_job(job, base / "scans", base / "hdri", base / "out", workers=0, progress=False)
    assert summary.ok and summary.examples == 2
    report = verify_dataset(base / "out")
    assert report.ok and not report.warnings, report.problems + report.warnings
    return [ex for path in sorted((base / "out").glob("shard-*.tar")) for ex in read_shard(path)]


def project(points: np.ndarray, K: np.ndarray, flip_v: bool = False) -> tuple[np.ndarray, np.ndarray]:
    u = K[0, 0] * points[:, 0] / points[:, 2] + K[0, 2]
    v = K[1, 1] * points[:, 1] / points[:, 2] + K[1, 2]
    if flip_v:
        v = (RES - 1) - v
    return np.rint(v).astype(int), np.rint(u).astype(int)


def alignment(example, points: np.ndarray, normals: np.ndarray, albedo: np.ndarray, flip_v: bool = False) -> dict:
    """Per surface point: the nearer of the two sides' depths at its pixel, and that side's albedo and normal."""
    layers, K = example.layers, np.asarray(example.meta["camera"]["K"])
    rows, cols = project(points, K, flip_v)
    inside = (rows >= 0) & (rows < RES) & (cols >= 0) & (cols < RES)
    mask = layers["mask"][..., 0] > 0
    # interior pixels only: at the silhouette a pixel's depth changes by more than the sphere's radius
    interior = mask & np.roll(mask, 1, 0) & np.roll(mask, -1, 0) & np.roll(mask, 1, 1) & np.roll(mask, -1, 1)
    r, c = rows.clip(0, RES - 1), cols.clip(0, RES - 1)
    keep = inside & interior[r, c]
    r, c, z = r[keep], c[keep], points[keep, 2]
    front, back = layers["depth_front"][r, c, 0], layers["depth_back"][r, c, 0]
    use_front = np.abs(z - front) <= np.abs(z - back)
    side = lambda a, b: np.where(use_front[:, None], a, b)  # noqa: E731
    depth_error = np.where(use_front, np.abs(z - front), np.abs(z - back))
    pixel_m = z / K[0, 0]                                   # the width of one pixel at the point's depth
    normal_cos = (normals[keep] * side(layers["normal_front"][r, c], layers["normal_back"][r, c])).sum(-1)
    albedo_error = np.abs(albedo[keep] - side(layers["albedo_front"][r, c], layers["albedo_back"][r, c])).max(-1)
    return {"count": int(keep.sum()), "front_share": float(use_front.mean()),
            "depth_in_pixels": depth_error / pixel_m, "normal_cos": normal_cos, "albedo_error": albedo_error}


def camera_points(example):
    p = example.points
    return p["surface_xyz"], p["surface_normal"], p["surface_albedo"]


def test_surface_points_lie_on_their_own_examples_maps(examples):
    for example in examples:
        result = alignment(example, *camera_points(example))
        assert result["count"] > 100 and 0.3 < result["front_share"] < 0.7, result["front_share"]
        # Interior pixels of a 0.5 m sphere: the depth changes by at most ~2 pixel widths across a pixel.
        assert np.percentile(result["depth_in_pixels"], 95) < 2.5, np.percentile(result["depth_in_pixels"], 95)
        assert np.percentile(result["normal_cos"], 5) > 0.95
        assert np.percentile(result["albedo_error"], 95) < 0.08     # the gradient across one pixel, linear albedo


def test_the_checks_fail_in_the_wrong_frame_or_with_a_flipped_row(examples):
    for example in examples:
        xyz, normals, albedo = camera_points(example)
        pose = np.asarray(example.meta["camera"]["cam_to_world"])
        world = xyz @ pose[:3, :3].T + pose[:3, 3]
        for result in (alignment(example, world, normals, albedo),
                       alignment(example, xyz, normals, albedo, flip_v=True)):
            bad = (result["count"] < 100 or np.percentile(result["depth_in_pixels"], 95) > 2.5
                   or np.percentile(result["normal_cos"], 5) < 0.95 or np.percentile(result["albedo_error"], 95) > 0.08)
            assert bad, result["count"]


def inside_by_the_maps(example, points: np.ndarray, flip_v: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Inside the (convex) sphere iff the point's z lies between the front and back depth of its pixel;
    returned for points clear of both surfaces by 3 pixel widths and projecting into the image."""
    layers, K = example.layers, np.asarray(example.meta["camera"]["K"])
    rows, cols = project(points, K, flip_v)
    inside_image = (rows >= 0) & (rows < RES) & (cols >= 0) & (cols < RES) & (points[:, 2] > 0)
    r, c = rows.clip(0, RES - 1), cols.clip(0, RES - 1)
    front, back, mask = layers["depth_front"][r, c, 0], layers["depth_back"][r, c, 0], layers["mask"][r, c, 0] > 0
    margin = 3 * points[:, 2] / K[0, 0]
    clear = inside_image & (~mask | ((np.abs(points[:, 2] - front) > margin) & (np.abs(points[:, 2] - back) > margin)))
    return clear, mask & (front < points[:, 2]) & (points[:, 2] < back)


def test_near_point_labels_agree_with_the_maps_and_fail_in_the_world_frame(examples):
    for example in examples:
        xyz, label = example.points["near_xyz"], example.points["near_inside"].astype(bool)
        clear, inside = inside_by_the_maps(example, xyz)
        assert clear.sum() > 100 and inside[clear].any() and (~inside[clear]).any()
        assert (inside[clear] == label[clear]).mean() > 0.99
        pose = np.asarray(example.meta["camera"]["cam_to_world"])
        clear_w, inside_w = inside_by_the_maps(example, xyz @ pose[:3, :3].T + pose[:3, 3])
        assert clear_w.sum() < 10 or (inside_w[clear_w] == label[clear_w]).mean() < 0.9
