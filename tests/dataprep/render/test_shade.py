"""Shaded RGB: furnace test (energy conservation) and alignment of its alpha with our own rays."""
import numpy as np
import OpenEXR
import pytest

from conftest import coloured_scan, sphere
from dataprep.render.cameras import look_at, orbit_pose, orthographic, perspective
from dataprep.inputs.hdri import load_environment
from dataprep.render.observe import observe
from dataprep.render.scene import build_scene
from dataprep.render.samplers import multijitter_count
from dataprep.render.shade import shade


def _constant_hdri(path, value):
    image = np.full((32, 64, 3), value, np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": image}) as f:
        f.write(str(path))
    return path


@pytest.mark.parametrize("albedo", [1.0, 0.5])
def test_furnace_white_and_grey_sphere_reflect_albedo_times_radiance(tmp_path, albedo):
    # A convex diffuse object in a uniform environment of radiance L sees only the environment,
    # so every visible point reflects exactly albedo * L. The HDRI's exposure normalisation
    # (1 / mean luminance) makes L = 1 whatever constant the file holds.
    environment = load_environment(_constant_hdri(tmp_path / "grey.exr", 7.0))
    assert environment.normalisation == pytest.approx(1 / 7.0, rel=1e-6)
    camera = perspective(48, 48, 30.0, orbit_pose(15, 10, 3.0))
    rs = build_scene(coloured_scan(sphere(0.5), albedo), camera, environment)
    rs.set_environment(rotation_deg=33.0, scale=environment.scale_for(ev=0.0))
    rgba = shade(rs, camera, spp=64, seed=3)
    interior = rgba[..., 3] == 1.0
    assert interior.sum() > 500
    radiance = rgba[..., :3][interior]
    # Monte Carlo: MIS between environment and BSDF sampling leaves some per-pixel noise (a few %
    # at 64 spp); the mean over ~600 pixels is within 1%, and the noise is unbiased around it.
    assert radiance.mean() == pytest.approx(albedo, rel=0.01)
    assert radiance.std() < 0.05 * albedo
    assert np.median(radiance) == pytest.approx(albedo, rel=0.01)
    # Premultiplied alpha: a silhouette pixel's radiance is its covered fraction times albedo.
    edge = (rgba[..., 3] > 0) & (rgba[..., 3] < 1)
    ratio = rgba[..., 0][edge] / rgba[..., 3][edge]
    assert np.median(ratio) == pytest.approx(albedo, rel=0.03)
    # Background: radiance 0 and alpha 0 (the environment is hidden from camera rays).
    assert (rgba[rgba[..., 3] == 0][:, :3] == 0).all()


@pytest.mark.parametrize("model", ["perspective", "orthographic"])
def test_alpha_covers_the_analytic_disc_where_our_rays_see_the_sphere(model):
    # An off-centre sphere and an off-centre principal point: a mirrored or shifted Mitsuba
    # sensor would move the alpha's centroid away from the mask's.
    radius, centre = 0.4, np.array([0.3, 0.15, 0.0])
    pose = look_at((0, 0, 3.0), (0, 0, 0))
    if model == "perspective":
        camera = perspective(64, 48, 40.0, pose)
        camera.K[0, 2] += 4.0
        camera.K[1, 2] -= 3.0
        fx = camera.K[0, 0]
        d = 3.0 - centre[2]
        # Projected disc of a sphere (an ellipse off axis); its area to first order is pi (f r / d)^2
        # times 1 / cos^3 of the off-axis angle (we allow 3%).
        cos = d / np.linalg.norm([centre[0], centre[1], d])
        area = np.pi * (fx * radius / np.sqrt(d ** 2 - radius ** 2)) ** 2 / cos ** 3
    else:
        camera = orthographic(64, 48, 2.0, pose)
        area = np.pi * (radius * camera.K[0, 0]) ** 2
    rs = build_scene(coloured_scan(sphere(radius, centre), 0.6), camera, constant_radiance=1.0)
    mask = observe(rs, camera)["mask"][..., 0]
    alpha = shade(rs, camera, spp=64, seed=0)[..., 3]
    assert alpha.sum() == pytest.approx(area, rel=0.03)
    assert mask.sum() == pytest.approx(area, rel=0.03)
    v, u = np.mgrid[:48, :64]
    for coordinate in (u, v):
        assert (alpha * coordinate).sum() / alpha.sum() == pytest.approx(
            (mask * coordinate).sum() / mask.sum(), abs=0.1)
    assert (alpha[mask > 0] > 0).all()


def test_same_seed_same_image_and_different_seed_different_noise():
    camera = perspective(32, 32, 30.0, orbit_pose(0, 0, 3.0))
    rs = build_scene(coloured_scan(sphere(0.5, subdivisions=3), 0.5), camera, constant_radiance=1.0)
    rs_env = build_scene(coloured_scan(sphere(0.5, subdivisions=3), 0.5), camera,
                         constant_radiance=1.0)
    a, b = shade(rs, camera, 4, seed=1), shade(rs_env, camera, 4, seed=1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, shade(rs, camera, 4, seed=2))


def test_swapping_the_hdri_equals_building_the_scene_with_it():
    from dataprep.inputs.hdri import Environment, solid_angle_mean_luminance

    rng = np.random.default_rng(0)
    maps = []
    for name, shape in (("a", (16, 32)), ("b", (32, 64))):
        radiance = rng.uniform(0.1, 4.0, (*shape, 3)).astype(np.float32)
        maps.append(Environment(name, None, radiance, solid_angle_mean_luminance(radiance)))
    camera = perspective(24, 24, 30.0, orbit_pose(10, 5, 3.0))
    scan = coloured_scan(sphere(0.5, subdivisions=3), 0.7)
    direct = build_scene(scan, camera, maps[1])
    swapped = build_scene(scan, camera, maps[0])
    swapped.set_environment_map(maps[1])
    for rs in (direct, swapped):
        rs.set_environment(rotation_deg=40.0, scale=maps[1].normalisation)
    np.testing.assert_array_equal(shade(direct, camera, 8, seed=4), shade(swapped, camera, 8, seed=4))


def test_multijitter_is_unbiased_and_less_noisy_than_independent(tmp_path):
    # Sphere under a sky twice as bright above as below: unlike the furnace, the integrand varies,
    # so the sampler's stratification shows. Noise = RMS of two renders' difference / sqrt(2).
    sky = np.ones((32, 64, 3), np.float32)
    sky[:16] = 2.0
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": sky}) as f:
        f.write(str(tmp_path / "sky.exr"))
    environment = load_environment(tmp_path / "sky.exr")
    camera = perspective(48, 48, 30.0, orbit_pose(15, 10, 3.0))
    stats = {}
    for sampler in ("independent", "multijitter"):
        rs = build_scene(coloured_scan(sphere(0.5), 0.5), camera, environment, sampler=sampler)
        rs.set_environment(rotation_deg=0.0, scale=environment.scale_for(ev=0.0))
        a, b = (shade(rs, camera, spp=64, seed=s) for s in (1, 2))
        inside = (a[..., 3] == 1.0) & (b[..., 3] == 1.0)
        stats[sampler] = (np.sqrt(np.mean((a - b)[inside, :3] ** 2) / 2), a[inside, :3].mean())
    (noise_iid, mean_iid), (noise_mj, mean_mj) = stats["independent"], stats["multijitter"]
    assert mean_mj == pytest.approx(mean_iid, rel=0.02)  # same integral
    # Measured: 0.40-0.44x at 64 spp here over 4 seed pairs (0.51-0.55x at 16, 0.63-0.66x at 8:
    # stratification gains grow with spp); 0.41x on CesiumMan at 64 spp (docs/performance.md).
    assert noise_mj < 0.7 * noise_iid, stats


def test_multijitter_sample_counts_are_mitsubas():
    from dataprep.variant import mitsuba
    mi = mitsuba()
    sampler = mi.load_dict({"type": "multijitter"})
    for spp in range(1, 300):
        fork = sampler.fork()
        fork.set_sample_count(spp)
        assert multijitter_count(spp) == fork.sample_count(), spp


def test_multijitter_refuses_a_spp_it_would_change():
    camera = perspective(16, 16, 30.0, orbit_pose(0, 0, 3.0))
    rs = build_scene(coloured_scan(sphere(0.5), 0.5), camera, None, constant_radiance=1.0)
    with pytest.raises(ValueError, match=r"spp = 32: Mitsuba's multijitter sampler would take 35 samples; use 30 or 35"):
        shade(rs, camera, spp=32, seed=0)
    rs = build_scene(coloured_scan(sphere(0.5), 0.5), camera, None, constant_radiance=1.0, sampler="independent")
    assert shade(rs, camera, spp=32, seed=0).shape == (16, 16, 4)
