"""Band-adaptive sampling (dataprep.render.band): the right pixels, the same estimator as Mitsuba's
own render, an exact merge, the same bytes twice, recorded and verified."""
import importlib.util
import json
import tarfile

import numpy as np
import pytest

from conftest import coloured_scan, sphere
from dataprep.checks.verify import check_band, verify_dataset
from dataprep.format.exr import decode_example
from dataprep.format.silhouette_band import band_pixels
from dataprep.inputs.hdri import load_environment
from dataprep.jobs.spec import JobError, parse_job
from dataprep.render.band import BandSettings, band_samples, band_seed, chunk_seed, merge, sample_band
from dataprep.render.cameras import look_at, orthographic
from dataprep.render.observe import observe
from dataprep.render.scene import build_scene
from dataprep.render.shade import shade
from dataprep.synth.procedural import write_synth_hdri

needs_oidn = pytest.mark.skipif(importlib.util.find_spec("pyoidn") is None, reason="pyoidn not installed here")


def test_band_is_the_covered_pixels_within_width_of_a_miss():
    # A 10 x 10 block of hits in a 20 x 20 frame, one covered pixel outside it whose centre
    # misses (alpha > 0), one corner of the block cut by nothing: rings counted by hand.
    mask = np.zeros((20, 20))
    mask[5:15, 5:15] = 1
    alpha = mask.copy()
    alpha[4, 9] = 0.3          # grazed: covered, centre misses
    alpha[0, 0] = 0.0
    ring = lambda n: (10 - 2 * (n - 1)) ** 2 - (10 - 2 * n) ** 2  # noqa: E731 - the n-th ring of the block
    assert len(band_pixels(mask, alpha, 1)) == ring(1) + 1 == 37
    assert len(band_pixels(mask, alpha, 2)) == ring(1) + ring(2) + 1 == 65
    assert len(band_pixels(mask, alpha, 0)) == 1          # only the grazed pixel
    assert len(band_pixels(mask, alpha, 5)) == 101        # the whole block and the grazed pixel
    assert 4 * 20 + 9 in band_pixels(mask, alpha, 1)
    # The frame's edge is a silhouette too: a block against the left edge has its column 0 in the band.
    edge = np.zeros((8, 8))
    edge[2:6, 0:4] = 1
    assert set(band_pixels(edge, edge, 1) % 8) == {0, 1, 2, 3}
    assert len(band_pixels(edge, edge, 1)) == 16 - 4   # rows 3-4 x columns 1-2 are 2 px from any miss
    assert len(band_pixels(np.zeros((4, 4)), np.zeros((4, 4)), 3)) == 0


@pytest.fixture(scope="module")
def disc_scene():
    # A grey sphere seen by an orthographic camera under a uniform environment of radiance 1:
    # a covered sample returns albedo in expectation (convex, diffuse: the furnace), so a pixel's
    # RGB is albedo x its alpha, and the alpha sums to the disc's area pi (r fx)^2.
    camera = orthographic(48, 48, 1.2, look_at((0, 0, 3.0), (0, 0, 0)))
    rs = build_scene(coloured_scan(sphere(0.4), 0.6), camera, constant_radiance=1.0)
    return rs, camera, observe(rs, camera)["mask"][..., 0]


def test_band_samples_follow_the_furnace_and_the_discs_area(disc_scene):
    rs, camera, mask = disc_scene
    first = shade(rs, camera, 16, seed=1)
    pixels = band_pixels(mask, first[..., 3], 2)
    band = band_samples(rs, camera, pixels, 256, band_seed(1))
    assert len(pixels) > 100
    # MIS between the environment and the BSDF leaves a little noise per sample (test_shade's furnace).
    assert band[:, :3].sum() / (3 * band[:, 3].sum()) == pytest.approx(0.6, rel=0.005)
    assert np.median(band[band[:, 3] > 0.5, 0] / band[band[:, 3] > 0.5, 3]) == pytest.approx(0.6, rel=0.01)
    merged = merge(first, pixels, band, 16, 256)
    area = np.pi * (0.4 * camera.K[0, 0]) ** 2
    assert merged[..., 3].sum() == pytest.approx(area, rel=0.005)
    # Outside the band nothing changed, bit for bit.
    outside = np.ones(mask.size, bool)
    outside[pixels] = False
    np.testing.assert_array_equal(merged.reshape(-1, 4)[outside], first.reshape(-1, 4)[outside])
    # Inside it each pixel is the count-weighted mean of both passes.
    np.testing.assert_allclose(merged.reshape(-1, 4)[pixels], (16 * first.reshape(-1, 4)[pixels] + 256 * band) / 272,
                               rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("sampler", ["multijitter", "independent"])
def test_band_samples_estimate_what_mitsubas_render_estimates(tmp_path, sampler):
    # A varying integrand (a procedural sky, a sphere): against a 1024-spp render, the band pass
    # at 64 spp has the same mean and the same per-pixel error as mi.render at 64 spp. With
    # multijitter that needs each pixel's lanes to form one stratified sequence (measured before
    # the fix: 3x the render's error, as noisy as independent samples).
    environment = load_environment(write_synth_hdri(tmp_path / "sky.exr", seed=0))
    camera = orthographic(40, 40, 1.2, look_at((0, 0.4, 3.0), (0, 0, 0)))
    rs = build_scene(coloured_scan(sphere(0.45), 0.7), camera, environment, sampler=sampler)
    rs.set_environment(30.0, environment.scale_for(0.0))
    mask = observe(rs, camera)["mask"][..., 0]
    pixels = band_pixels(mask, mask, 40)  # every covered pixel
    reference = shade(rs, camera, 1024, 99).reshape(-1, 4)[pixels]
    renders = [shade(rs, camera, 64, seed).reshape(-1, 4)[pixels] for seed in (1, 2)]
    bands = [band_samples(rs, camera, pixels, 64, seed) for seed in (11, 12)]
    rms = lambda images: np.mean([np.sqrt(np.mean((x - reference) ** 2, axis=0)) for x in images], axis=0)  # noqa: E731
    np.testing.assert_allclose(rms(bands), rms(renders), rtol=0.2)  # RGB and alpha
    np.testing.assert_allclose(np.mean(bands, axis=(0, 1)), reference.mean(axis=0), rtol=0.01)


def test_a_band_too_large_for_one_launch_goes_in_launches_with_seeds_of_their_own(disc_scene):
    # Launch 0 keeps the band's seed, so a band that fits one launch is unchanged bit for bit; a
    # band split into launches of 40 pixels is as close to a converged render as one launch, and
    # no launch repeats another's random numbers.
    rs, camera, mask = disc_scene
    pixels = band_pixels(mask, mask, 3)
    whole = band_samples(rs, camera, pixels, 64, 7)
    np.testing.assert_array_equal(band_samples(rs, camera, pixels, 64, 7, max_lanes=64 * len(pixels)), whole)
    split = band_samples(rs, camera, pixels, 64, 7, max_lanes=64 * 40)
    assert split.shape == whole.shape and len(pixels) > 3 * 40
    np.testing.assert_array_equal(split[:40], whole[:40])   # launch 0: the same seed, the same pixels
    assert chunk_seed(7, 0) == 7 and len({chunk_seed(7, c) for c in range(8)}) == 8
    reference = band_samples(rs, camera, pixels, 1024, 99)
    error = lambda x: np.sqrt(np.mean((x - reference) ** 2))  # noqa: E731
    assert error(split) == pytest.approx(error(whole), rel=0.3)
    assert not np.array_equal(split[40:], whole[40:])       # later launches: seeds of their own


def test_the_same_inputs_give_the_same_bytes_and_the_seed_is_its_own_stream(disc_scene):
    rs, camera, mask = disc_scene
    first = shade(rs, camera, 4, seed=5)
    runs = [sample_band(rs, camera, first, mask, BandSettings(2, 16), 4, 5) for _ in range(2)]
    assert runs[0][0].tobytes() == runs[1][0].tobytes()
    assert runs[0][2] == runs[1][2]
    np.testing.assert_array_equal(runs[0][1], band_pixels(mask, first[..., 3], 2))
    record = runs[0][2]
    assert (record["width"], record["spp"], record["pixels"]) == (2, 16, len(band_pixels(mask, first[..., 3], 2)))
    assert record["seed"] == band_seed(5) != 5
    other = sample_band(rs, camera, first, mask, BandSettings(2, 16), 4, 6)[0]
    assert other.tobytes() != runs[0][0].tobytes()


def test_job_keys_are_checked_and_recorded():
    job = parse_job({"render": {"band_width": 3, "band_spp": 56}})
    assert job.render.band_settings == BandSettings(3, 56)
    assert parse_job({}).render.band_settings is None
    # A job without the keys keeps its fingerprint (the keys were added later).
    assert parse_job({}).fingerprint() == parse_job({"render": {"band_width": 0, "band_spp": 0}}).fingerprint()
    for render, reason in (({"band_width": 3}, "give both"), ({"band_spp": 16}, "give both"),
                           ({"band_width": 2, "band_spp": 32}, r"band_spp \(--band-spp\): spp = 32"),
                           ({"band_width": -1, "band_spp": 16}, "must not be negative"),
                           ({"band_width": 1, "band_spp": 16, "band_denoised": True}, "needs a band pass and a denoiser")):
        with pytest.raises(JobError, match=reason):
            parse_job({"render": render}, "job.toml")


def test_check_band_recounts_the_band_from_the_layers():
    mask = np.zeros((12, 12, 1), np.float32)
    mask[3:9, 3:9] = 1
    rgb = np.zeros((12, 12, 4), np.float32)
    rgb[..., 3] = mask[..., 0]
    layers = {"mask": mask, "rgb": rgb}
    good = {"render": {"band": {"width": 1, "spp": 16, "pixels": 20}}}
    assert check_band(good, layers, (1, 16)) == []
    assert "give a band of 20 pixels" in check_band({"render": {"band": {"width": 1, "spp": 16, "pixels": 19}}},
                                                     layers, (1, 16))[0]
    assert "job's band_width, band_spp are 2, 16" in check_band(good, layers, (2, 16))[0]
    assert "render.band is null" in check_band({"render": {"band": None}}, layers, (1, 16))[0]
    # Kept raw under a denoiser: the band must equal the raw RGB.
    noisy = rgb.copy()
    layers["rgb_noisy"] = noisy
    kept = {"render": {"denoise": {"denoiser": "oidn"}, "band": {"width": 1, "spp": 16, "pixels": 20, "denoised": False}}}
    assert check_band(kept, layers, (1, 16)) == []
    noisy[3, 5, 0] = 0.25   # a band pixel (row 3 is the block's edge)
    assert "rgb differs from rgb_noisy at band pixel (row 3, column 5)" in check_band(kept, layers, (1, 16))[0]
    noisy[3, 5, 0] = 0.0
    noisy[5, 5, 0] = 0.25   # inside the band's ring: the denoiser's
    assert check_band(kept, layers, (1, 16)) == []
    assert check_band({"render": {"band": None}}, layers, (0, 0)) == []


@needs_oidn
def test_a_band_sampled_denoised_job_renders_and_verifies(tmp_path):
    from dataprep.jobs.execute import run_job
    from dataprep.synth.procedural import write_synth_person

    write_synth_person(tmp_path / "scans" / "person", seed=0)
    job = parse_job({"image": {"resolution": 48}, "camera": {"views_per_scan": 2},
                     "render": {"spp": 4, "band_width": 2, "band_spp": 16, "denoise": "oidn", "keep_noisy": True},
                     "points": {"surface": 256, "near_per_sigma": 128, "uniform": 64}})
    assert run_job(job, tmp_path / "scans", None, tmp_path / "ds", workers=0, progress=False).ok
    assert verify_dataset(tmp_path / "ds").ok
    with tarfile.open(next((tmp_path / "ds").glob("*.tar"))) as tar:
        metas = [json.load(tar.extractfile(m)) for m in tar.getmembers() if m.name.endswith(".json")]
    assert len(metas) == 2
    for meta in metas:
        band = meta["render"]["band"]
        assert (band["width"], band["spp"], band["seed"]) == (2, 16, band_seed(meta["seed"] & 0xFFFFFFFF))
        assert band["pixels"] > 0 and meta["render"]["denoise"]["denoiser"] == "oidn" and band["denoised"] is False
    # The band kept raw: there rgb is rgb_noisy bit for bit, elsewhere the denoiser's output.
    with tarfile.open(next((tmp_path / "ds").glob("*.tar"))) as tar:
        exr = next(m for m in tar.getmembers() if m.name.endswith(".exr"))
        layers = decode_example(tar.extractfile(exr).read(), exr.name)
    pixels = band_pixels(layers["mask"][..., 0], layers["rgb"][..., 3], 2)
    rgb, noisy = layers["rgb"].reshape(-1, 4), layers["rgb_noisy"].reshape(-1, 4)
    np.testing.assert_array_equal(rgb[pixels], noisy[pixels])
    outside = np.setdiff1d(np.flatnonzero(layers["mask"][..., 0].ravel() > 0), pixels)
    assert (rgb[outside] != noisy[outside]).any()
    # A manifest whose job asks for another band disagrees with every example.
    manifest = tmp_path / "ds" / "manifest.json"
    data = json.loads(manifest.read_text())
    data["job"]["render"].update(band_width=3)
    manifest.write_text(json.dumps(data))
    problems = verify_dataset(tmp_path / "ds").problems
    assert sum("render.band has width 2, spp 16, but the job's band_width, band_spp are 3, 16" in p
               for p in problems) == 2, problems


@needs_oidn
def test_a_lost_band_sampled_shard_renders_again_to_the_same_bytes(tmp_path):
    # A worker killed mid-shard leaves no shard; the resumed job renders it again, and with a band
    # pass and a denoiser it converges to the very bytes of the first run.
    from dataprep.jobs.execute import run_job
    from dataprep.synth.procedural import write_synth_person

    for k in range(2):
        write_synth_person(tmp_path / "scans" / f"person{k}", seed=k)
    job = parse_job({"image": {"resolution": 40}, "camera": {"views_per_scan": 2}, "output": {"examples_per_shard": 2},
                     "render": {"spp": 4, "band_width": 1, "band_spp": 9, "denoise": "oidn"},
                     "points": {"surface": 128, "near_per_sigma": 64, "uniform": 32}})
    out = tmp_path / "ds"
    assert run_job(job, tmp_path / "scans", None, out, workers=1, progress=False).ok
    shards = sorted(out.glob("*.tar"))
    assert len(shards) == 2
    first = shards[0].read_bytes()
    shards[0].unlink()
    assert run_job(job, tmp_path / "scans", None, out, workers=1, progress=False).ok
    assert shards[0].read_bytes() == first
    assert verify_dataset(out).ok


def test_dataprep_view_takes_the_band_flags_and_refuses_half_of_them(tmp_path, capsys):
    from dataprep.cli import main
    from dataprep.synth.procedural import write_synth_person

    scan = write_synth_person(tmp_path / "person", seed=0)
    assert main(["view", "--scan", str(scan), "--out", str(tmp_path / "bad"), "--band-width", "2"]) == 2
    assert "band_spp (--band-spp) = 0: give both" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    assert main(["view", "--scan", str(scan), "--out", str(tmp_path / "out"), "--resolution", "32", "--spp", "4",
                 "--views", "1", "--band-width", "1", "--band-spp", "9"]) == 0
    meta = json.loads(next((tmp_path / "out").glob("*.json")).read_text())
    assert (meta["render"]["band"]["width"], meta["render"]["band"]["spp"]) == (1, 9)
    assert meta["render"]["band"]["pixels"] > 0
