"""Rays through mesh edges (issue 14): every masked pixel has the nearest front and the farthest back hit.

The meshes are dataprep.synth.adversarial's: a UV sphere seen along its pole, whose meridian edges lie
under the image diagonals' pixel centres, and a box of axis-aligned grid faces, whose vertices
lie under pixel centres. Each test first shows that the pixel-centre rays alone (the maps before
the watertight pass) get some pixels wrong on that input, so a pass cannot come from an easy one.
"""
import numpy as np
import pytest

from conftest import coloured_scan, ray_sphere
from dataprep.synth.adversarial import grid_box, uv_sphere
from dataprep.render.cameras import look_at, orthographic, perspective
from dataprep.render.observe import DEPTH, _gaps, _pits, _trace, observe, suspicious_pixels, trace_watertight
from dataprep.render.scene import build_scene
from dataprep.render.shade import shade

R = 0.3
BOX_LO, BOX_HI = np.array([-0.5, -0.5, -0.25]), np.array([0.5, 0.5, 0.25])


@pytest.fixture(scope="module")
def sphere_scan():
    return coloured_scan(uv_sphere(R), 0.5)


@pytest.fixture(scope="module")
def box_scan():
    return coloured_scan(grid_box(), 0.5)


def _errors(camera, valid, values, near, far, inside, tolerance) -> dict:
    """Wrong pixels against the closed form: the nearest front and the farthest back surface."""
    n = camera.height * camera.width
    origins, directions = camera.pixel_rays()
    z = lambda t: camera.world_to_camera(origins + directions * np.nan_to_num(t)[:, None])[:, 2]  # noqa: E731
    front, back = valid[:n], valid[n:]
    return {"unmasked": int((inside & ~front).sum()),
            "back missing": int((front & ~back).sum()),
            "front not nearest": int((front & (np.abs(values[DEPTH, :n] - z(near)) > tolerance)).sum()),
            "back not farthest": int((front & (np.abs(values[DEPTH, n:] - z(far)) > tolerance)).sum())}


def _sphere_truth(camera):
    origins, directions = camera.pixel_rays()
    near, far, _ = ray_sphere(origins, directions, np.zeros(3), R)
    b = (origins * directions).sum(1)
    closest = np.linalg.norm(origins - b[:, None] * directions, axis=1)
    # Every pixel whose line passes the sphere inside its faceted silhouette must be masked.
    return near, far, closest < R * 0.999


def _box_truth(camera):
    origins, directions = camera.pixel_rays()
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (BOX_LO - origins) / directions, (BOX_HI - origins) / directions
    near, far = np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)
    return near, far, near < far - 1e-6


SPHERE_VIEWS = [(model, size, eye) for model in ("perspective", "orthographic")
                for size in (64, 192) for eye in ((0, 0, 3.0), (0, 0, -3.0))]


def _sphere_camera(model, size, eye):
    pose = look_at(eye, (0, 0, 0))
    return perspective(size, size, 20.0, pose) if model == "perspective" else orthographic(size, size, 0.8, pose)


def test_uv_sphere_along_its_pole_has_no_slipped_pixel(sphere_scan):
    before_total = 0
    for model, size, eye in SPHERE_VIEWS:
        camera = _sphere_camera(model, size, eye)
        scene = build_scene(sphere_scan, camera)
        near, far, inside = _sphere_truth(camera)
        before = _errors(camera, *_trace(scene, camera)[:2], near, far, inside, 2e-3 * R)
        before_total += sum(before.values())
        maps = observe(scene, camera)
        valid = np.concatenate([maps["mask"].ravel() > 0, np.linalg.norm(maps["normal_back"], axis=-1).ravel() > 0.5])
        values = np.zeros((7, len(valid)))
        values[DEPTH] = np.concatenate([maps["depth_front"].ravel(), maps["depth_back"].ravel()])
        after = _errors(camera, valid, values, near, far, inside, 2e-3 * R)
        assert after == dict.fromkeys(after, 0), (model, size, eye, before, after)
        # Nothing masked off the sphere.
        assert not (valid[:len(inside)] & np.isnan(near)).any()
    assert before_total > 20   # the input does make the pixel-centre rays slip (measured: 168)


@pytest.mark.parametrize("size", [40, 80, 160])
def test_grid_aligned_box_has_no_slipped_pixel(box_scan, size):
    before_total = 0
    for eye, up in (((0, 0, 3.0), (0, 1, 0)), ((0, 0, -3.0), (0, 1, 0)), ((0, 3.0, 0), (0, 0, 1))):
        for camera in (perspective(size, size, 30.0, look_at(eye, (0, 0, 0), up)),
                       orthographic(size, size, size / 64.0, look_at(eye, (0, 0, 0), up))):
            scene = build_scene(box_scan, camera)
            near, far, inside = _box_truth(camera)
            before_total += sum(_errors(camera, *_trace(scene, camera)[:2], near, far, inside, 1e-3).values())
            valid, values, _ = trace_watertight(scene, camera)
            after = _errors(camera, valid, values, near, far, inside, 1e-3)
            assert after == dict.fromkeys(after, 0), (size, eye, camera.model, after)
    assert before_total > 0    # measured 5, 16 and 23 wrong pixels at 40, 80 and 160 px


def test_unsuspicious_pixels_keep_their_pixel_centre_ray_bit_for_bit(sphere_scan):
    camera = _sphere_camera("perspective", 192, (0, 0, 3.0))
    scene = build_scene(sphere_scan, camera)
    plain_valid, plain_values, from_behind = _trace(scene, camera)
    suspicious = np.tile(suspicious_pixels(camera, plain_valid, plain_values, from_behind).ravel(), 2)
    valid, values, retraced = trace_watertight(scene, camera)
    assert 0 < retraced < 0.01 * camera.width * camera.height
    np.testing.assert_array_equal(valid[~suspicious], plain_valid[~suspicious])
    np.testing.assert_array_equal(values[:, ~suspicious], plain_values[:, ~suspicious])
    again = trace_watertight(scene, camera)           # deterministic, retraced pixels included
    np.testing.assert_array_equal(again[0], valid)
    np.testing.assert_array_equal(again[1], values)


def test_pixels_traced_again_for_nothing_keep_their_pixel_centre_hit():
    # A one-sided quad: every back ray meets it from behind, so every masked pixel is suspicious,
    # and the centre pixel's ray passes exactly through the diagonal edge. The offset rays confirm
    # the same surface, so every value stays the pixel-centre ray's, bit for bit.
    import trimesh
    quad = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    colours = np.array([[1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]], np.float32)
    camera = perspective(33, 33, 40.0, look_at((0, 0, 4.0), (0, 0, 0)))
    scene = build_scene(coloured_scan(quad, colours), camera)
    plain_valid, plain_values, _ = _trace(scene, camera)
    valid, values, retraced = trace_watertight(scene, camera)
    assert retraced == plain_valid[:33 * 33].sum() > 0
    np.testing.assert_array_equal(valid, plain_valid)
    np.testing.assert_array_equal(values, plain_values)


def test_detectors_on_hand_made_maps():
    depth = np.array([[1.0, 1.0, 1.0, 1.0],
                      [1.0, 2.0, 1.0, 1.0],     # (1, 1): deeper than both row and both column neighbours
                      [1.0, 1.0, 1.0, 5.0],     # (2, 3): right border, but deeper than both column neighbours
                      [1.0, 1.5, 1.5, 1.0]])    # a two-pixel dip on the bottom border: one deeper neighbour each
    hit = np.ones_like(depth, bool)
    tolerance = np.full(depth.shape, 0.25)
    expected = np.zeros_like(hit)
    expected[1, 1] = expected[2, 3] = True
    np.testing.assert_array_equal(_pits(depth, hit, tolerance), expected)
    np.testing.assert_array_equal(_pits(depth, hit, np.full(depth.shape, 1.5)), depth > 4)  # deeper than tolerance
    hit[1, 2] = hit[0, 1] = False                # neighbours that missed do not count: (1, 1) has
    expected[1, 1] = False                       # neither a full row nor a full column any more
    np.testing.assert_array_equal(_pits(depth, hit, tolerance), expected)
    gaps = np.zeros_like(hit)
    gaps[1, 2] = gaps[0, 1] = True               # each a miss between two hits on its row
    np.testing.assert_array_equal(_gaps(hit), gaps)


def test_rgb_coverage_has_no_hole_along_the_pole(sphere_scan):
    # The path tracer's samples fall at random inside each pixel, never on an edge except with
    # probability zero, so its alpha needs no watertight pass; this shows it has none to fix.
    camera = _sphere_camera("perspective", 64, (0, 0, 3.0))
    rgba = shade(build_scene(sphere_scan, camera, constant_radiance=1.0), camera, 16, 0)
    _, _, inside = _sphere_truth(camera)
    origins, directions = camera.pixel_rays()
    b = (origins * directions).sum(1)
    well_inside = np.linalg.norm(origins - b[:, None] * directions, axis=1) < R * 0.95
    assert well_inside.sum() > 500
    assert (rgba[..., 3].ravel()[well_inside] == 1.0).all()
