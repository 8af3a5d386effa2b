"""Denoising the shaded RGB (dataprep.render.denoise): closer to a converged render, alpha untouched,
deterministic, recorded in the metadata, and refused where the job makes no sense."""
import importlib.util
import json

import numpy as np
import pytest

from conftest import coloured_scan, sphere
from dataprep.render.denoise import (CROP_GRID, CROP_MARGIN, DenoiseSettings, covered_box, covered_colour, denoise_example,
                              denoise_rgba, guides_from_maps, oidn_filter)
from dataprep.format.exr import read_example
from dataprep.inputs.hdri import load_environment
from dataprep.jobs.spec import JobError, JobSpec, parse_job
from dataprep.render.observe import observe
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.render.shade import shade
from dataprep.synth.procedural import write_synth_hdri, write_synth_person
from dataprep.checks.verify import check_layers
from dataprep.inputs.prepare import prepare_scan
from dataprep.render.views import ViewSettings, camera_for, render_views

RESOLUTION = 96
# pyoidn has wheels for x86-64 only (pyproject.toml): elsewhere the tests that run OIDN skip, and
# the last test checks that such a machine refuses the denoiser with the reason.
needs_oidn = pytest.mark.skipif(importlib.util.find_spec("pyoidn") is None, reason="pyoidn not installed here")


def relmse(x, ref, where):
    return float(((x[where, :3] - ref[where, :3]) ** 2 / (ref[where, :3] ** 2 + 0.01)).mean())


@pytest.fixture(scope="module")
def sky(tmp_path_factory):
    return load_environment(write_synth_hdri(tmp_path_factory.mktemp("sky") / "sky.exr", seed=0))


def _scene(scan, environment):
    _, radius = bounding_sphere(scan.vertices)
    camera = camera_for(radius, 30.0, ViewSettings(resolution=RESOLUTION))
    rs = build_scene(scan, camera, environment)
    rs.set_environment(20.0, environment.scale_for(0.0))
    return rs, camera, observe(rs, camera)


@needs_oidn
@pytest.mark.parametrize("subject", ["textured person", "smooth sphere"])
def test_denoised_4_spp_is_closer_to_1024_spp_than_raw_inside_and_at_the_silhouette(tmp_path, sky, subject):
    # The smooth sphere is the case where guides taken as stored (one ray per pixel centre) made
    # OIDN worse than raw at the silhouette; the textured person is where denoising must keep texture.
    scan = (prepare_scan(write_synth_person(tmp_path / "person", seed=0)) if subject == "textured person"
            else coloured_scan(sphere(0.5), 0.6))
    rs, camera, maps = _scene(scan, sky)
    reference = shade(rs, camera, 1024, 99)  # 32 x 32 multijitter grid: an independent, converged render
    raw = shade(rs, camera, 4, 1)
    guides = guides_from_maps(raw[..., 3], maps["mask"][..., 0], maps["albedo_front"], maps["normal_front"])
    denoised = denoise_rgba(raw, *guides, threads=2)
    covered = reference[..., 3] > 0
    from scipy import ndimage
    interior = ndimage.binary_erosion(maps["mask"][..., 0] > 0, iterations=2)
    silhouette = covered & ~interior
    assert interior.sum() > 300 and silhouette.sum() > 100
    # Measured at 96 px: person 3.9e-2 -> 1.1e-2 (all), sphere 6.7e-2 -> 6.4e-3.
    assert relmse(denoised, reference, covered) < 0.5 * relmse(raw, reference, covered)
    assert relmse(denoised, reference, interior) < 0.5 * relmse(raw, reference, interior)
    assert relmse(denoised, reference, silhouette) < relmse(raw, reference, silhouette)
    # Coverage is the render's, bit for bit; premultiplied colour is 0 where nothing is covered.
    assert np.array_equal(denoised[..., 3], raw[..., 3])
    assert (denoised[raw[..., 3] == 0, :3] == 0).all() and (denoised[..., :3] >= 0).all()


def test_guides_are_premultiplied_by_alpha_and_grazed_pixels_take_the_nearest_hit():
    # A hand-made 1 x 4 strip: two hit pixels, one grazed pixel (alpha 0.25, centre missed), background.
    alpha = np.array([[1.0, 0.5, 0.25, 0.0]], np.float32)
    mask = np.array([[1, 1, 0, 0]], np.float32)
    albedo = np.array([[[0.2, 0.4, 0.6], [0.8, 0.6, 0.4], [0, 0, 0], [0, 0, 0]]], np.float32)
    normal = np.array([[[0, 0, -1], [0, 1, 0], [0, 0, 0], [0, 0, 0]]], np.float32)
    a, n = guides_from_maps(alpha, mask, albedo, normal)
    np.testing.assert_allclose(a[0], [[0.2, 0.4, 0.6], [0.4, 0.3, 0.2], [0.2, 0.15, 0.1], [0, 0, 0]], atol=1e-7)
    np.testing.assert_allclose(n[0], [[0, 0, -1], [0, 0.5, 0], [0, 0.25, 0], [0, 0, 0]], atol=1e-7)


@needs_oidn
def test_same_inputs_and_thread_count_give_the_same_bytes(sky):
    rs, camera, maps = _scene(coloured_scan(sphere(0.5), 0.6), sky)
    raw = shade(rs, camera, 4, 1)
    guides = guides_from_maps(raw[..., 3], maps["mask"][..., 0], maps["albedo_front"], maps["normal_front"])
    for threads in (1, 2):
        first = denoise_rgba(raw, *guides, threads=threads)
        assert first.tobytes() == denoise_rgba(raw.copy(), *(g.copy() for g in guides), threads=threads).tobytes()


def test_covered_box_is_the_covered_pixels_widened_by_the_margin_and_snapped_to_the_grid():
    assert (CROP_MARGIN, CROP_GRID) == (16, 16)  # the numbers below are worked out for these
    alpha = np.zeros((200, 120), np.float32)
    alpha[40, 50] = 0.1     # the covered pixels span rows 40-150 and columns 50-108
    alpha[150, 108] = 1.0
    # rows: 40 - 16 = 24 -> down to 16; 150 + 1 + 16 = 167 -> up to 176; columns: 34 -> 32; 125 -> 128, clipped to 120
    assert covered_box(alpha) == (slice(16, 176), slice(32, 120))
    alpha[:] = 0
    alpha[3, 3] = 0.5       # near the corner the box stops at the frame
    assert covered_box(alpha) == (slice(0, 32), slice(0, 32))
    assert covered_box(np.zeros((8, 8), np.float32)) is None


@needs_oidn
def test_the_denoised_box_matches_oidn_on_the_whole_frame_and_ignores_extra_background(sky):
    rs, camera, maps = _scene(coloured_scan(sphere(0.5), 0.6), sky)
    raw = shade(rs, camera, 4, 1)
    reference = np.pad(shade(rs, camera, 1024, 99), ((48, 48), (48, 48), (0, 0)))
    guides = guides_from_maps(raw[..., 3], maps["mask"][..., 0], maps["albedo_front"], maps["normal_front"])

    def framed(pixels: int):  # the render with `pixels` of empty frame added on every side
        pad = ((pixels, pixels), (pixels, pixels), (0, 0))
        return np.pad(raw, pad), *(np.pad(g, pad) for g in guides)

    rgba, albedo, normal = framed(48)  # the sphere fills the 96 px render; here it takes 44% of the frame
    rows, cols = covered_box(rgba[..., 3])
    assert (rows.stop - rows.start) * (cols.stop - cols.start) < 0.5 * rgba[..., 3].size
    boxed = denoise_rgba(rgba, albedo, normal, threads=1)
    whole = covered_colour(oidn_filter(rgba[..., :3], albedo, normal, quality="high", threads=1), rgba[..., 3:])
    covered = rgba[..., 3] > 0
    # The box moves the output by a small fraction of its error against a converged render
    # (measured here 6.0e-5 against 2.7e-3; at 512 px 3e-6 against 6e-3, docs/performance.md).
    assert 0 < relmse(boxed, whole, covered) < 0.05 * relmse(whole, reference, covered)
    assert relmse(boxed, reference, covered) < 1.05 * relmse(whole, reference, covered)
    # 64 px more (a whole number of grid cells): the box holds the same pixels at the same grid
    # phase, so the output is the same bytes and the added frame stays 0.
    wider = denoise_rgba(*framed(48 + 64), threads=1)
    assert wider[64:-64, 64:-64].tobytes() == boxed.tobytes()
    assert not wider[:64].any() and not wider[:, :64].any()
    # Nothing covered: nothing to filter, an all-zero RGB.
    empty = np.zeros((32, 32, 4), np.float32)
    assert not denoise_rgba(empty, empty[..., :3], empty[..., :3]).any()


def test_nan_in_the_rgb_its_alpha_or_a_guide_is_refused_with_the_reason_and_the_example():
    zeros = np.zeros((8, 8, 3), np.float32)
    for channel, guide, what in ((0, None, "RGBA"), (3, None, "RGBA"), (None, 0, "albedo guide"), (None, 1, "normal guide")):
        rgba, guides = np.zeros((8, 8, 4), np.float32), [zeros.copy(), zeros.copy()]
        if channel is not None:
            rgba[3, 3, channel] = np.nan
        else:
            guides[guide][3, 3, 1] = np.inf
        with pytest.raises(ValueError, match=f"the {what} to denoise holds NaN"):
            denoise_rgba(rgba, *guides)
    layers = {"rgb": np.full((8, 8, 4), np.nan, np.float32), "mask": np.ones((8, 8, 1), np.float32),
              "albedo_front": zeros, "normal_front": zeros}
    with pytest.raises(ValueError, match="^person_v003: the RGBA to denoise holds NaN"):
        denoise_example(layers, DenoiseSettings("oidn"), threads=1, example_id="person_v003")
    assert "rgb_noisy" not in layers  # nothing half-done is left in the example


@needs_oidn
def test_views_record_the_denoiser_and_keep_the_noisy_rgb_only_when_asked(tmp_path, sky):
    scan = prepare_scan(write_synth_person(tmp_path / "person", seed=0))
    settings = ViewSettings(resolution=48, spp=4, denoise="oidn", keep_noisy=True)
    render_views(scan, sky, tmp_path / "kept", [0.0], settings, previews=False)
    render_views(scan, sky, tmp_path / "plain", [0.0], ViewSettings(resolution=48, spp=4, denoise="oidn"), previews=False)
    render_views(scan, sky, tmp_path / "raw", [0.0], ViewSettings(resolution=48, spp=4), previews=False)
    meta = json.loads((tmp_path / "kept" / "person_v000.json").read_text())
    assert meta["render"]["spp"] == 4
    record = meta["render"]["denoise"]
    import pyoidn

    from dataprep.variant import render_threads
    assert record["denoiser"] == "oidn" and record["quality"] == "high" and record["keep_noisy"] is True
    assert record["oidn_version"] == pyoidn.version.oidn_version and record["threads"] == render_threads()
    assert "covered box" in record["region"] and meta["software"]["pyoidn"] == "2.5.1.0"
    assert json.loads((tmp_path / "raw" / "person_v000.json").read_text())["render"]["denoise"] is None
    kept = read_example(tmp_path / "kept" / "person_v000.exr")
    plain = read_example(tmp_path / "plain" / "person_v000.exr")
    raw = read_example(tmp_path / "raw" / "person_v000.exr")
    assert "rgb_noisy" in kept and "rgb_noisy" not in plain and "rgb_noisy" not in raw
    assert np.array_equal(kept["rgb_noisy"], raw["rgb"])   # the raw layer is the undenoised render
    assert np.array_equal(kept["rgb"], plain["rgb"])       # keeping it changes nothing else
    assert not np.array_equal(kept["rgb"][..., :3], raw["rgb"][..., :3])
    assert check_layers(kept, 48) == [] and check_layers(plain, 48) == []
    # verify catches a denoiser that changed coverage
    kept["rgb_noisy"][10, 10, 3] = 0.5 if kept["rgb"][10, 10, 3] != 0.5 else 0.25
    assert any("rgb_noisy.A differs" in p for p in check_layers(kept, 48))


@needs_oidn
def test_denoise_example_leaves_the_geometry_maps_alone():
    rng = np.random.default_rng(0)
    mask = np.zeros((16, 16, 1), np.float32)
    mask[4:12, 4:12] = 1
    layers = {"rgb": np.concatenate([rng.uniform(0, 2, (16, 16, 3)) * mask, mask], -1).astype(np.float32),
              "mask": mask, "albedo_front": (rng.uniform(0, 1, (16, 16, 3)) * mask).astype(np.float32),
              "normal_front": (np.array([0, 0, -1.0]) * mask).astype(np.float32)}
    before = {k: v.copy() for k, v in layers.items()}
    record = denoise_example(layers, DenoiseSettings("oidn"), threads=1)
    assert record["denoiser"] == "oidn" and "rgb_noisy" not in layers
    for name in ("mask", "albedo_front", "normal_front"):
        assert np.array_equal(layers[name], before[name])


def test_job_keys_are_checked_and_old_jobs_keep_their_fingerprint():
    job = parse_job({"render": {"denoise": "oidn", "spp": 16, "keep_noisy": True, "denoise_quality": "fast"}})
    assert job.render.denoise_settings == DenoiseSettings("oidn", "fast", True)
    assert parse_job({}).render.denoise_settings is None
    for render, reason in (({"denoise": "optix"}, "not one of"), ({"keep_noisy": True}, "needs denoise"),
                           ({"denoise": "oidn", "keep_noisy": 1}, "expected true or false"),
                           ({"denoise": "oidn", "denoise_quality": "best"}, "not one of"),
                           ({"denoise_quality": "fast"}, 'denoise_quality = "fast" .* needs denoise')):
        with pytest.raises(JobError, match=reason) as error:
            parse_job({"render": render}, "job.toml")
        assert "job.toml" in str(error.value) and "[render]" in str(error.value)
    # OIDN on tiny images is not to be trusted (dataprep.render.denoise.MIN_RESOLUTION): a 1 px frame came back at 6% of its value.
    with pytest.raises(JobError, match="at least 32 px") as error:
        parse_job({"image": {"resolution": 16}, "render": {"denoise": "oidn"}}, "job.toml")
    assert "[image] resolution" in str(error.value)
    assert parse_job({"image": {"resolution": 16}}).image.resolution == 16  # without a denoiser any size still goes
    # The default job's fingerprint as computed before the denoise keys existed (commit e98a0f6):
    # datasets rendered then must still resume.
    assert JobSpec().fingerprint() == "d25bd195393d72aaff5e0ede16c09e047bdb814f31c7632baa5b5d15949e9a4f"
    assert parse_job({"render": {"denoise": "oidn"}}).fingerprint() != JobSpec().fingerprint()


@needs_oidn
def test_a_subject_smaller_than_a_pixel_centre_spacing_denoises_without_guides_from_hits():
    # Coverage but no pixel-centre hit anywhere (a thin limb far away): no nearest hit to copy, so
    # the guides stay 0 there; the denoiser must still run and keep coverage and background.
    rgba = np.zeros((16, 16, 4), np.float32)
    rgba[7:9, 7:9] = [0.3, 0.2, 0.1, 0.25]
    zeros = np.zeros((16, 16, 3), np.float32)
    albedo, normal = guides_from_maps(rgba[..., 3], np.zeros((16, 16)), zeros, zeros)
    assert not albedo.any() and not normal.any()
    out = denoise_rgba(rgba, albedo, normal, threads=1)
    assert np.array_equal(out[..., 3], rgba[..., 3]) and (out[rgba[..., 3] == 0, :3] == 0).all()
    assert np.isfinite(out).all() and (out[..., :3] >= 0).all()


def test_a_machine_without_pyoidn_refuses_the_denoiser_before_rendering(monkeypatch, tmp_path, capsys):
    # pyoidn has wheels for x86-64 only (Linux, Windows, Intel macOS) (pyproject.toml installs it there): on an
    # ARM cluster a job asking for it must stop before anything renders, with the reason, not fail
    # once per example. The job file itself still parses there (it is the same job everywhere).
    import importlib.util

    import dataprep.render.denoise
    from dataprep.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(dataprep.render.denoise.importlib.util, "find_spec",
                        lambda name, *a: None if name == "pyoidn" else real(name, *a))
    job = tmp_path / "arm.toml"
    job.write_text('[render]\nspp = 16\ndenoise = "oidn"\n')
    assert parse_job({"render": {"denoise": "oidn"}}).render.denoise == "oidn"
    scan = write_synth_person(tmp_path / "scans" / "person", seed=0)
    assert main(["render", "--scans", str(tmp_path / "scans"), "--job", str(job), "--out", str(tmp_path / "ds"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "pyoidn" in err and '[render] denoise = "oidn"' in err and not (tmp_path / "ds").exists()
    assert main(["view", "--scan", str(scan.parent), "--out", str(tmp_path / "out"), "--denoise", "oidn"]) == 2
    assert "pyoidn" in capsys.readouterr().err and not (tmp_path / "out").exists()
    # Without the denoiser the same machine renders as before.
    assert main(["view", "--scan", str(scan.parent), "--out", str(tmp_path / "plain"), "--resolution", "32",
                 "--spp", "4", "--views", "1"]) == 0


def test_view_flags_that_contradict_each_other_are_refused_with_the_flag(tmp_path, capsys):
    from dataprep.cli import main

    scan = write_synth_person(tmp_path / "person", seed=0)
    for flags, reason in ((["--keep-noisy"], "keep_noisy (--keep-noisy) needs denoise"),
                          (["--denoise-quality", "fast"], "--denoise-quality needs --denoise oidn"),
                          (["--denoise", "oidn", "--resolution", "16"], "at least 32 px")):
        assert main(["view", "--scan", str(scan), "--out", str(tmp_path / "out")] + flags) == 2, flags
        assert reason in capsys.readouterr().err, flags
    assert not (tmp_path / "out").exists()


@needs_oidn
def test_verify_checks_the_raw_rgb_and_that_the_layers_match_the_job(tmp_path):
    from dataprep.jobs.execute import run_job
    from dataprep.checks.verify import verify_dataset

    write_synth_person(tmp_path / "scans" / "person", seed=0)
    job = parse_job({"image": {"resolution": 32}, "camera": {"views_per_scan": 1},
                     "render": {"spp": 4, "denoise": "oidn", "keep_noisy": True}})
    assert run_job(job, tmp_path / "scans", None, tmp_path / "ds", workers=0, progress=False).ok
    assert verify_dataset(tmp_path / "ds").ok
    # The manifest now says the job kept no raw RGB and used no denoiser: both disagree with the examples.
    manifest = tmp_path / "ds" / "manifest.json"
    data = json.loads(manifest.read_text())
    data["job"]["render"].update(denoise="none", keep_noisy=False)
    manifest.write_text(json.dumps(data))
    problems = verify_dataset(tmp_path / "ds").problems
    assert any("layer rgb_noisy is present, but the job's keep_noisy is false" in p for p in problems), problems
    assert any("render.denoise is set, but the job's denoise is none" in p for p in problems), problems
    # The raw layer gets the same value checks as rgb.
    layers = {"rgb": np.zeros((4, 4, 4), np.float32), "mask": np.zeros((4, 4, 1), np.float32)}
    from dataprep.format.schema import OBSERVATION_LAYERS
    for layer in OBSERVATION_LAYERS:
        layers[layer.name] = np.zeros((4, 4, len(layer.channels)), np.float32)
    layers["rgb_noisy"] = layers["rgb"].copy()
    layers["rgb_noisy"][1, 2, 0] = -0.5
    assert any("rgb_noisy is negative" in p for p in check_layers(layers)), check_layers(layers)
    layers["rgb_noisy"][1, 2, 0] = 0.5
    assert any("rgb_noisy is not premultiplied" in p for p in check_layers(layers)), check_layers(layers)
