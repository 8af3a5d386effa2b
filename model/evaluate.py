"""`model eval`: the paper's metrics on a test set, as best-of-N and mean ± std over N samples.

What is scored is the 3D sample, as the paper's metrics are computed "by rendering 3D
predictions" (supp.): the image metrics compare the observation set rendered from each sample's
reconstructed surface (sphere-traced, ``sample(render_surface=True)``) and its shaded front with
the truth, the 3D metrics its mesh. The generator's last prediction x0_bar is scored too, as
separate ``x0bar_*`` metrics labelled as such (in the miniature the two differed by 6 dB on the
back albedo).

Ground truth comes from the test shards themselves: the rendered observation set (image
metrics) and the example's 3D point samples (3D metrics): surface points and normals for
Chamfer and normal consistency, and labelled points for two volumetric IoUs (inside =
generalised winding number of the predicted mesh > 0.5, so open meshes work): ``iou`` over the
points drawn uniformly in the scan's padded bounding box (the usual volumetric IoU; which points
those are comes from the dataset's manifest beside the shard), ``iou_near`` over all labelled
points, most of them within centimetres of the surface, which makes it stricter. Meshes are
aligned to the ground truth by rigid ICP without scale first. docs/model.md states every
definition (model/metrics.py pins each one).
"""
from __future__ import annotations

import json
from pathlib import Path

import igl
import numpy as np

from dataprep.format.manifest import MANIFEST
from dataprep.format.shards import decode_json, decode_members, iter_members

from . import metrics
from .data import expand_shards
from .normalise import ALBEDO, NORMALS, srgb_encode
from .config import DEFAULT_MESH_RESOLUTION
from .sample import conditioning_from_example, sample, shaded_images, write_outputs

IMAGE_METRICS = {  # name -> higher is better
    "albedo_front_psnr": True, "albedo_front_ssim": True, "albedo_back_psnr": True, "albedo_back_ssim": True,
    "normal_front_angle": False, "normal_back_angle": False, "shaded_front_psnr": True, "shaded_front_ssim": True,
}
MESH_METRICS = {"chamfer_e3": False, "normal_consistency": True, "iou": True, "iou_near": True}
X0BAR = "x0bar_"   # prefix of the image metrics of the generator's output (not a 3D sample)
X0BAR_METRICS = {X0BAR + name: higher for name, higher in IMAGE_METRICS.items()}


def _image_metrics(x0_pred, cond, shaded) -> dict:
    mask = cond.mask[0, 0].numpy() > 0
    pred = x0_pred.permute(1, 2, 0).numpy()
    true = cond.x0[0].permute(1, 2, 0).numpy()
    out = {}
    for side, s in (("front", ALBEDO[0]), ("back", ALBEDO[1])):
        a, b = (pred[..., s] + 1) / 2, (true[..., s] + 1) / 2
        out[f"albedo_{side}_psnr"] = metrics.psnr(a, b, mask, data_range=1.0)
        out[f"albedo_{side}_ssim"] = metrics.ssim(a, b, data_range=1.0, mask=mask)
    for side, s in (("front", NORMALS[0]), ("back", NORMALS[1])):
        out[f"normal_{side}_angle"] = metrics.angular_error_deg(pred[..., s], true[..., s], mask)
    image01 = (cond.image[0].permute(1, 2, 0).numpy() + 1) / 2
    shaded = srgb_encode(np.clip(shaded, 0.0, 1.0))   # linear C in the image's encoding (model.normalise.tone_map)
    # The image is 0 outside the mask; so is the prediction (SSIM's windows see across the silhouette,
    # and C there is shading of the background's x0 = 0: measured, it drove SSIM below 0 at 32 px).
    shaded = np.where(mask[..., None], shaded, image01)
    out["shaded_front_psnr"] = metrics.psnr(shaded, image01, mask, data_range=1.0)
    out["shaded_front_ssim"] = metrics.ssim(shaded, image01, data_range=1.0, mask=mask)
    return out


def uniform_kind(shard: Path) -> int | None:
    """The near_kind value of the points drawn uniformly in the scan's padded box (dataprep.render.points:
    len(sigmas_m)), from the manifest of the dataset the shard belongs to; None when there is no
    manifest or the job drew no uniform points."""
    try:
        points = json.loads((Path(shard).parent / MANIFEST).read_text())["job"]["points"]
        return len(points["sigmas_m"]) if int(points["uniform"]) > 0 else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _iou(predicted_inside: np.ndarray, inside: np.ndarray) -> float | None:
    union = np.logical_or(predicted_inside, inside).sum()
    return float(np.logical_and(predicted_inside, inside).sum() / union) if union else None


def _mesh_metrics(mesh, points, seed: int, uniform: int | None) -> dict:
    if mesh is None:
        return {name: None for name in MESH_METRICS}
    surface, normals = points["surface_xyz"].astype(np.float64), points["surface_normal"].astype(np.float64)
    pred_points, pred_normals = metrics.sample_surface(mesh, len(surface), seed)
    rotation, translation, _ = metrics.rigid_icp(pred_points, surface)
    aligned = metrics.apply_rigid(pred_points, rotation, translation)
    aligned_normals = pred_normals @ rotation.T
    near, inside = points["near_xyz"].astype(np.float64), points["near_inside"] > 0
    vertices = metrics.apply_rigid(np.asarray(mesh.vertices, np.float64), rotation, translation)
    predicted_inside = igl.fast_winding_number(vertices, np.asarray(mesh.faces, np.int64), near) > 0.5
    in_box = points["near_kind"] == uniform if uniform is not None else np.zeros(len(near), bool)
    return {"chamfer_e3": metrics.chamfer_e3(aligned, surface),
            "normal_consistency": metrics.normal_consistency(aligned, aligned_normals, surface, normals),
            "iou": _iou(predicted_inside[in_box], inside[in_box]) if in_box.any() else None,
            "iou_near": _iou(predicted_inside, inside)}


def distinct_scans_first(shards) -> list[tuple[Path, str, str]]:
    """(shard, key, scan id) of every example, ordered so that any first N cover as many people as
    there are: each scan's first view in shard order, then each scan's second view, and so on.
    Reads the shards' JSON members only."""
    by_scan: dict[str, list[tuple[Path, str]]] = {}
    for path in expand_shards(shards):
        for key, members in iter_members(path):
            scan = decode_json(members["json"], f"{path}:{key}.json").get("scan", {}).get("id", key)
            by_scan.setdefault(scan, []).append((path, key))
    rounds = max((len(views) for views in by_scan.values()), default=0)
    return [(*views[k], scan) for k in range(rounds) for scan, views in by_scan.items() if k < len(views)]


def _selected_examples(shards, max_examples: int | None):
    """(shard, its uniform point kind, example) to score, distinct scans first, each decoded once."""
    chosen = distinct_scans_first(shards)[:max_examples]
    rank = {(path, key): i for i, (path, key, _) in enumerate(chosen)}
    found = []
    for path in dict.fromkeys(path for path, _, _ in chosen):
        uniform = uniform_kind(path)
        for key, members in iter_members(path):
            if (path, key) in rank:
                found.append((rank[path, key], path, uniform, decode_members(path, key, members)))
    return [item[1:] for item in sorted(found, key=lambda item: item[0])]


def evaluate(model, cfg, shards, *, num_samples: int, steps: int, max_examples: int | None = None,
             render_every: int = 0, mesh_resolution: int = DEFAULT_MESH_RESOLUTION, seed: int = 0,
             out: Path | None = None) -> dict:
    """The paper's metrics on the test examples of ``shards``; with ``max_examples``, the first
    of them in distinct_scans_first's order (the report's ``scored`` lists them with their scan)."""
    per_example, scored = {}, []
    lpips_reason = metrics.lpips_or_none(np.zeros((16, 16, 3)), np.zeros((16, 16, 3)))[1]
    for path, uniform, example in _selected_examples(shards, max_examples):
        scored.append({"key": example.key, "scan": example.meta["scan"]["id"], "shard": str(path)})
        cond = conditioning_from_example(example, cfg, f"{path}:")
        result = sample(model, cfg, cond, num_samples=num_samples, steps=steps, render_every=render_every,
                        seed=seed, mesh_resolution=mesh_resolution, render_surface=True)
        surface, generated = result["x0_surface"], result["x0"]
        shaded_surface, shaded_generated = shaded_images(model, cond, surface), shaded_images(model, cond, generated)
        samples = []
        for i in range(num_samples):
            row = _image_metrics(surface[i], cond, shaded_surface[i])
            row.update({X0BAR + k: v for k, v in _image_metrics(generated[i], cond, shaded_generated[i]).items()})
            row.update(_mesh_metrics(result["meshes"][i], example.points, seed + i, uniform))
            samples.append(row)
        per_example[example.key] = {"samples": samples, "seconds_per_sample": result["seconds"]["per_sample"]}
        if out is not None:
            write_outputs(model, cond, result, Path(out) / "samples" / example.key)
    return {"num_samples": num_samples, "steps": steps, "render_every": render_every, "examples": per_example,
            "scored": scored, "summary": _summary(per_example),
            "lpips": f"not computed: {lpips_reason}" if lpips_reason else "computed"}


def strategy_timings(model, cfg, shards, steps: int, mesh_resolution: int = DEFAULT_MESH_RESOLUTION) -> dict:
    """The paper's Table 1 strategies on one example, one sample each: render every 1, 10, 25
    steps and final only -> strategy -> that run's summary (seconds and metrics)."""
    out = {}
    for every in (1, 10, 25, 0):
        timed = evaluate(model, cfg, shards, num_samples=1, steps=steps, max_examples=1, render_every=every,
                         mesh_resolution=mesh_resolution)
        out["final only" if every == 0 else f"render every {every}"] = timed["summary"]
    return out


def _summary(per_example: dict) -> dict:
    """Per metric: best-of-N per example averaged over examples, and mean ± std over all samples."""
    out = {}
    for name, higher in {**IMAGE_METRICS, **MESH_METRICS, **X0BAR_METRICS}.items():
        best, values = [], []
        for entry in per_example.values():
            vals = [s[name] for s in entry["samples"] if s[name] is not None and np.isfinite(s[name])]
            if vals:
                best.append(metrics.summarise(vals, higher)["best"])
                values += vals
        out[name] = None if not values else {"best_of_n": float(np.mean(best)), "mean": float(np.mean(values)),
                                             "std": float(np.std(values)), "higher_is_better": higher}
    seconds = [e["seconds_per_sample"] for e in per_example.values()]
    out["seconds_per_sample"] = float(np.mean(seconds)) if seconds else None
    return out


def markdown_table(report: dict) -> str:
    """A table laid out like the paper's Tables 1-2: 3D, albedo F/B, normals F/B, shaded F."""
    s = report["summary"]
    columns = [("Ch. ×10⁻³ ↓", "chamfer_e3"), ("NC ↑", "normal_consistency"), ("IoU ↑", "iou"),
               ("IoU near ↑", "iou_near"),
               ("Alb. F PSNR ↑", "albedo_front_psnr"), ("Alb. F SSIM ↑", "albedo_front_ssim"),
               ("Alb. B PSNR ↑", "albedo_back_psnr"), ("Alb. B SSIM ↑", "albedo_back_ssim"),
               ("Nor. F Ang. ↓", "normal_front_angle"), ("Nor. B Ang. ↓", "normal_back_angle"),
               ("Sha. F PSNR ↑", "shaded_front_psnr"), ("Sha. F SSIM ↑", "shaded_front_ssim")]
    header = "| | s / sample | " + " | ".join(c for c, _ in columns) + " |"
    rule = "|" + "---|" * (len(columns) + 2)
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    best = f"| best of N = {report['num_samples']} | {fmt(s['seconds_per_sample'])} | " + " | ".join(
        fmt(s[k]["best_of_n"]) if s[k] else "n/a" for _, k in columns) + " |"
    mean = "| mean ± std | | " + " | ".join(
        f"{s[k]['mean']:.3f} ± {s[k]['std']:.3f}" if s[k] else "n/a" for _, k in columns) + " |"
    x0bar = lambda k: s.get(X0BAR + k)  # noqa: E731 - no 3D metrics: x0_bar is images only
    generator = f"| x0_bar (generator output, best of N; not a 3D sample) | | " + " | ".join(
        fmt(x0bar(k)["best_of_n"]) if x0bar(k) else "—" for _, k in columns) + " |"
    note = (f"\nRows 1-2 score the 3D sample: its surface rendered (observation set, shaded front) and its mesh; "
            f"row 3 the generator's last prediction x0_bar. IoU: points uniform in the scan's padded box; "
            f"IoU near: all labelled points (mostly within centimetres of the surface).\n"
            f"LPIPS: {report['lpips']}. {len(report['examples'])} examples of "
            f"{len({row['scan'] for row in report.get('scored', [])})} scans, distinct scans first "
            f"({', '.join(row['key'] for row in report.get('scored', []))}), {report['steps']} DDIM steps.")
    return "\n".join([header, rule, best, mean, generator]) + "\n" + note + "\n"


def write_report(report: dict, out: Path) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(report, indent=1, default=float))
    (out / "metrics.md").write_text(markdown_table(report))
