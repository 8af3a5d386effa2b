"""`model sample`: outputs for an RGBA photo and a shard example, every strategy, and clear
errors for bad inputs. Uses a tiny checkpoint trained for two steps on the synthetic person."""
import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import parse_job
from dataprep.format.preview import contact_sheet_size
from dataprep.synth.procedural import write_synth_inputs
from model import cli
from model.config import tiny
from model.diffusion import Diffusion
from model.sample import from_shard_example, load_model, make_denoiser, render_image, sample, shaded_images
from model.samplers import FINAL_ONLY, ddim_sample, initial_noise
from model.train import train

JOB = {"image": {"resolution": 64}, "camera": {"views_per_scan": 2}, "render": {"spp": 4},
       "points": {"surface": 512, "near_per_sigma": 256, "uniform": 64}}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("sample")
    scans, hdris = write_synth_inputs(root / "inputs")
    assert run_job(parse_job(JOB), scans, hdris, root / "shards", workers=0, progress=False).ok
    result = train(tiny(), root / "shards", root / "run", max_steps=2, progress=False)
    return root, result["checkpoint"]


def _rgba_photo(path, size=(90, 120)):
    """A person-like blob on a transparent background (alpha = mask)."""
    rgba = np.zeros((size[1], size[0], 4), np.uint8)
    rgba[20:110, 35:55] = (200, 80, 60, 255)
    rgba[10:25, 38:52] = (220, 170, 140, 255)
    Image.fromarray(rgba).save(path)
    return path


def _sample(args, capsys):
    code = cli.main(["sample", *map(str, args)])
    captured = capsys.readouterr()
    return code, captured


def test_rgba_photo_gives_meshes_observations_heatmaps_and_summary(trained, tmp_path, capsys):
    root, checkpoint = trained
    out = tmp_path / "photo"
    code, captured = _sample(["--checkpoint", checkpoint, "--image", _rgba_photo(tmp_path / "p.png"),
                              "--num-samples", "2", "--steps", "3", "--mesh-resolution", "32", "--out", out], capsys)
    assert code == 0, captured.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == 2 and summary["seeds"] == [0, 1] and len(summary["steps"]) == 3
    names = {p.name for p in out.iterdir()}
    for i in range(2):
        assert {f"sample_{i:02d}.exr", f"sample_{i:02d}.png", f"sample_{i:02d}_shaded.png"} <= names
        with Image.open(out / f"sample_{i:02d}.png") as sheet:   # 8 maps, 3 to a row, 64 px enlarged to 256
            assert sheet.size == contact_sheet_size(64, 64) == (3 * 256, 3 * (16 + 256))
        if summary["meshes"][i] == "ok":
            assert {f"sample_{i:02d}.ply", f"sample_{i:02d}.glb", f"sample_{i:02d}.obj"} <= names
        else:
            assert "zero crossing" in summary["meshes"][i]  # a reason, never a silent gap
    assert {f"variance_{m}_{s}.png" for m in ("albedo", "normal", "depth") for s in ("front", "back")} <= names


@pytest.mark.parametrize("render_every", ["final", "1", "2"])
def test_every_strategy_runs_on_a_shard_example(trained, tmp_path, capsys, render_every):
    root, checkpoint = trained
    out = tmp_path / render_every
    code, captured = _sample(["--checkpoint", checkpoint, "--shards", root / "shards", "--key", "synth_person_v000",
                              "--num-samples", "1", "--steps", "3", "--render-every", render_every,
                              "--mesh-resolution", "32", "--out", out], capsys)
    assert code == 0, captured.err
    steps = json.loads((out / "summary.json").read_text())["steps"]
    expected = {"final": [False] * 3, "1": [True] * 3, "2": [True, False, True]}[render_every]
    assert [s["render"] for s in steps] == expected


def test_bad_inputs_are_clear_errors(trained, tmp_path, capsys):
    root, checkpoint = trained
    rgb = tmp_path / "rgb.png"
    Image.fromarray(np.full((40, 40, 3), 128, np.uint8)).save(rgb)
    code, captured = _sample(["--checkpoint", checkpoint, "--image", rgb, "--out", tmp_path / "a"], capsys)
    assert code == 2 and "no mask" in captured.err and "rgb.png" in captured.err
    empty = tmp_path / "empty.png"
    Image.fromarray(np.zeros((40, 40, 4), np.uint8)).save(empty)
    code, captured = _sample(["--checkpoint", checkpoint, "--image", empty, "--out", tmp_path / "b"], capsys)
    assert code == 2 and "no person" in captured.err
    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"not a checkpoint")
    code, captured = _sample(["--checkpoint", bogus, "--image", _rgba_photo(tmp_path / "p.png"), "--out",
                              tmp_path / "c"], capsys)
    assert code == 2 and "bogus.pt" in captured.err
    code, captured = _sample(["--checkpoint", tmp_path / "missing.pt", "--image", rgb, "--out", tmp_path / "d"], capsys)
    assert code == 2 and "missing.pt" in captured.err


def test_eval_writes_json_and_a_paper_style_table(trained, tmp_path, capsys):
    root, checkpoint = trained
    out = tmp_path / "eval"
    code = cli.main(["eval", "--checkpoint", str(checkpoint), "--shards", str(root / "shards"), "--num-samples", "2",
                     "--steps", "2", "--max-examples", "1", "--mesh-resolution", "32", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "metrics.json").read_text())
    summary = report["summary"]
    # The summary recomputed by hand from the per-sample rows it reports: best of N per example
    # (max where higher is better, min otherwise) averaged over examples; mean and std over samples.
    for name, higher in (("albedo_front_psnr", True), ("albedo_back_ssim", True), ("normal_front_angle", False),
                         ("shaded_front_psnr", True)):
        rows = [[s[name] for s in example["samples"]] for example in report["examples"].values()]
        flat = [v for row in rows for v in row]
        mean = sum(flat) / len(flat)
        assert summary[name] == pytest.approx({
            "best_of_n": sum(max(row) if higher else min(row) for row in rows) / len(rows), "mean": mean,
            "std": math.sqrt(sum((v - mean) ** 2 for v in flat) / len(flat)), "higher_is_better": higher}), name
    assert report["lpips"].startswith("not computed")  # never a faked number
    table = (out / "metrics.md").read_text()
    assert "best of N = 2" in table and "mean ± std" in table and "Alb. B PSNR" in table
    assert "x0_bar (generator output" in table
    # The image metrics are the 3D sample's (issue 16): recomputed here from the surface rendered
    # by sample(render_surface=True) with the same seeds; x0_bar's are the x0bar_* ones.
    from model.evaluate import _image_metrics
    model, cfg = load_model(checkpoint)
    key = next(iter(report["examples"]))
    cond = from_shard_example(root / "shards", key, cfg)
    again = sample(model, cfg, cond, num_samples=2, steps=2, mesh_resolution=32, render_surface=True)
    for i, row in enumerate(report["examples"][key]["samples"]):
        surface = _image_metrics(again["x0_surface"][i], cond, shaded_images(model, cond, again["x0_surface"])[i])
        generated = _image_metrics(again["x0"][i], cond, shaded_images(model, cond, again["x0"])[i])
        for name in ("albedo_back_psnr", "normal_front_angle", "shaded_front_psnr"):
            assert row[name] == pytest.approx(surface[name]) and row["x0bar_" + name] == pytest.approx(generated[name])
        assert row["albedo_back_psnr"] != row["x0bar_albedo_back_psnr"]   # two different things were scored
    # The shaded front is scored in the image's encoding: the linear C = A s, clipped and sRGB-encoded
    # by the standard's formula written out here, against the conditioning image (issue 16, item 6).
    from model.metrics import psnr
    linear = np.clip(shaded_images(model, cond, again["x0_surface"])[0], 0.0, 1.0)
    encoded = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.maximum(linear, 0.0031308) ** (1 / 2.4) - 0.055)
    image01 = (cond.image[0].permute(1, 2, 0).numpy() + 1) / 2
    mask = cond.mask[0, 0].numpy() > 0
    assert report["examples"][key]["samples"][0]["shaded_front_psnr"] == pytest.approx(psnr(encoded, image01, mask))
    # SSIM's windows cross the silhouette: outside the mask the prediction is the image's background.
    from model.metrics import ssim
    encoded[~mask] = image01[~mask]
    assert report["examples"][key]["samples"][0]["shaded_front_ssim"] == pytest.approx(
        ssim(encoded, image01, data_range=1.0, mask=mask))
    # Both IoUs: the uniform one from the dataset manifest's point settings, the near-point one beside it.
    rows = report["examples"][key]["samples"]
    assert any(row["chamfer_e3"] is not None for row in rows)        # a mesh was scored
    for row in rows:
        if row["chamfer_e3"] is not None:
            assert row["iou"] is not None and row["iou_near"] is not None
    assert "IoU near" in table


def test_render_surface_is_the_render_of_the_last_surface(trained):
    """sample(render_surface=True): final only adds one render of S^(1)(x_1, I), which equals a
    render of the features the sampler's last step saw; with render steps it is the last x0."""
    root, checkpoint = trained
    model, cfg = load_model(checkpoint)
    cond = from_shard_example(root / "shards", "synth_person_v000", cfg)
    final = sample(model, cfg, cond, num_samples=2, steps=3, render_every=0, mesh_resolution=32, render_surface=True)
    plain = sample(model, cfg, cond, num_samples=2, steps=3, render_every=0, mesh_resolution=32)
    assert torch.equal(plain["x0"], final["x0"]) and plain["x0_surface"] is None
    # Rebuild x_1 as the sampler does (3 DDIM steps from seeds 0 and 1) and render its surface.
    trace = {}
    x_T, generators = initial_noise((14, *cond.mask.shape[2:]), [0, 1])
    observed = cond.mask.expand(2, -1, -1, -1) * model.observed.view(1, -1, 1, 1)
    ddim_sample(make_denoiser(model, cond, 2, 1.0, trace), x_T, observed, Diffusion(cfg.diffusion), 3, 0.0,
                generators, FINAL_ONLY, half_range=model.x0_half_range)
    x_1, t_1 = trace["last"]
    with torch.no_grad():
        features, _, _ = model.features(x_1, cond.image.expand(2, -1, -1, -1), t_1)
    expected = render_image(model, features, cond.K.expand(2, -1, -1), cond.z_ref.expand(2),
                            cond.mask.expand(2, -1, -1, -1))
    torch.testing.assert_close(final["x0_surface"], expected)
    assert not torch.equal(final["x0_surface"], final["x0"])      # the render, not generate's x0
    every = sample(model, cfg, cond, num_samples=1, steps=2, render_every=1, mesh_resolution=32, render_surface=True)
    assert every["x0_surface"] is every["x0"]
