"""model/normalise.py against values computed by hand here: the per-channel map of x0, its clipping
and background, the camera depth of the scan centre, and the conditioning image of a render
(tone_map) and of a photo (photo_to_condition) against the sRGB standard's own numbers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model import normalise
from model.normalise import ALBEDO, BACKGROUND, DEPTHS, NORMALS

Z_REF = 2.5
DEPTH_SCALE = 0.25     # metres per unit; the scene volume (1 m) is then +-4 units


def hand_pixel() -> tuple[np.ndarray, np.ndarray]:
    """One stored foreground pixel (albedo, normals, depths in metres) and its normalised values by hand."""
    stored, expected = np.zeros(14, np.float32), np.zeros(14, np.float32)
    stored[ALBEDO[0]], expected[ALBEDO[0]] = (0.25, 0.5, 1.0), (-0.5, 0.0, 1.0)            # 2 a - 1
    stored[ALBEDO[1]], expected[ALBEDO[1]] = (0.0, 0.75, 0.125), (-1.0, 0.5, -0.75)
    stored[NORMALS[0]] = expected[NORMALS[0]] = (0.0, 0.6, -0.8)                          # unchanged
    stored[NORMALS[1]] = expected[NORMALS[1]] = (0.0, -0.6, 0.8)
    stored[DEPTHS[0]], expected[DEPTHS[0]] = 2.375, -0.5                                   # (z - z_ref) / 0.25 m
    stored[DEPTHS[1]], expected[DEPTHS[1]] = 4.0, 4.0                                      # 6 clipped to 1 m / 0.25 m
    return stored, expected


def test_normalise_x0_by_hand_in_both_layouts():
    stored, expected = hand_pixel()
    x0 = np.stack([stored, stored])[None]                       # (1, 2, 14): a foreground and a background pixel
    mask = np.array([[1, 0]])
    out = normalise.normalise_x0(x0, mask, Z_REF, DEPTH_SCALE)
    np.testing.assert_array_equal(out[0, 0], expected)
    assert (out[0, 1] == BACKGROUND).all()
    channel_first = normalise.normalise_x0(torch.from_numpy(x0).permute(2, 0, 1), torch.from_numpy(mask), Z_REF,
                                           DEPTH_SCALE, channel_axis=0)
    np.testing.assert_array_equal(channel_first.permute(1, 2, 0).numpy(), out)
    # On the foreground the inverse gives the stored values back, except the clipped back depth.
    back = normalise.denormalise_x0(out[0, 0], Z_REF, DEPTH_SCALE)
    unclipped = np.ones(14, bool)
    unclipped[DEPTHS[1]] = False
    np.testing.assert_allclose(back[unclipped], stored[unclipped], atol=1e-7)


def test_depth_scale_is_independent_of_the_scene_volume():
    """The first wave's 1 m gives the old values; any scale clips at the same 1 m of scene volume."""
    stored, _ = hand_pixel()
    old = normalise.normalise_x0(stored[None], np.ones(1), Z_REF, 1.0)[0]
    assert old[DEPTHS[0]] == pytest.approx(-0.125) and old[DEPTHS[1]] == 1.0           # 1.5 m clipped at 1 m
    for scale in (0.1, 0.25, 0.5):
        half = normalise.x0_half_range(scale)
        assert (half[np.r_[ALBEDO[0], ALBEDO[1], NORMALS[0], NORMALS[1]]] == 1).all()
        assert half[DEPTHS[0]] == pytest.approx(normalise.SCENE_HALF_EXTENT_M / scale)
        out = normalise.normalise_x0(stored[None], np.ones(1), Z_REF, scale)[0]
        assert out[DEPTHS[1]] * scale == pytest.approx(normalise.SCENE_HALF_EXTENT_M)


class _Obs:
    def __init__(self, albedo=True, normals=True, depth=True, back=True):
        self.albedo, self.normals, self.depth, self.back = albedo, normals, depth, back


def test_observed_channels_of_the_ablations():
    channels = lambda *slices: sorted(c for s in slices for c in range(s.start, s.stop))  # noqa: E731
    assert normalise.observed_channels(_Obs()).all()
    assert list(np.flatnonzero(normalise.observed_channels(_Obs(depth=False)))) == channels(*ALBEDO, *NORMALS)
    assert list(np.flatnonzero(normalise.observed_channels(_Obs(normals=False)))) == channels(*ALBEDO, *DEPTHS)
    assert list(np.flatnonzero(normalise.observed_channels(_Obs(back=False)))) == channels(ALBEDO[0], NORMALS[0],
                                                                                          DEPTHS[0])


def test_srgb_encode_has_finite_gradients_at_black_and_the_toe():
    x = torch.tensor([0.0, 0.0031308, 0.01, 0.5, 1.0], dtype=torch.float64, requires_grad=True)
    y = normalise.srgb_encode(x)
    y.sum().backward()
    y = y.detach()
    assert torch.isfinite(x.grad).all() and x.grad[0] == pytest.approx(12.92)
    # The standard's values: 0.5 linear -> 0.7354 encoded, 0.01 -> 0.0998.
    assert float(y[3]) == pytest.approx(0.735357, abs=1e-5) and float(y[2]) == pytest.approx(0.099853, abs=1e-5)


def look_at_origin(centre) -> np.ndarray:
    """OpenCV cam_to_world (x right, y down, z forward) of a camera at ``centre`` looking at the world
    origin with world +y up, built here from the definition."""
    centre = np.asarray(centre, float)
    forward = -centre / np.linalg.norm(centre)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = centre
    return pose


@pytest.mark.parametrize("centre", [(0, 0, 2.5), (2.5, 0, 0), (1.2, 0.7, -1.9)])
def test_reference_depth_is_the_distance_to_the_origin_along_the_optical_axis(centre):
    assert normalise.reference_depth(look_at_origin(centre)) == pytest.approx(float(np.linalg.norm(centre)))


def test_reference_depth_of_a_camera_looking_past_the_origin():
    """A camera at (0, 0, 3) turned 30 degrees about y: the origin lies 3 cos 30 ahead along its axis."""
    angle = math.radians(30)
    pose = look_at_origin((0, 0, 3))
    turn = np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
    pose[:3, :3] = turn @ pose[:3, :3]
    assert normalise.reference_depth(pose) == pytest.approx(3 * math.cos(angle))


# sRGB (IEC 61966-2-1) pairs as commonly tabulated: 8-bit code -> linear value.
SRGB_TABLE = {0: 0.0, 10: 0.0030353, 50: 0.0318960, 128: 0.2158605, 188: 0.5028865, 255: 1.0}


def srgb_decode(v: np.ndarray) -> np.ndarray:
    """The standard's decoding (the inverse direction from tone_map's encoding), by hand."""
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


@pytest.mark.parametrize("code, linear", SRGB_TABLE.items())
def test_tone_map_encodes_srgb(code, linear):
    encoded = (float(normalise.tone_map(np.array([linear]))[0]) + 1) / 2
    assert encoded * 255 == pytest.approx(code, abs=1e-3)
    # Control: a plain 2.2 gamma, the usual approximation, misses the table by far more on mid-tones.
    if code in (10, 50, 128):
        assert abs(linear ** (1 / 2.2) * 255 - code) > 0.5


def test_tone_map_clips_exposes_and_agrees_between_numpy_and_torch():
    radiance = np.array([[-0.5, 0.0, 0.2158605], [1.0, 3.0, 0.1079303]], np.float32)
    out = normalise.tone_map(radiance)
    assert out[0, 0] == out[0, 1] == -1.0 and out[1, 0] == out[1, 1] == 1.0              # clipped to [0, 1] first
    np.testing.assert_allclose(normalise.tone_map(radiance[1, 2:], exposure=2.0), out[0, 2:], atol=1e-6)   # 2 x radiance
    np.testing.assert_array_equal(normalise.tone_map(torch.from_numpy(radiance)).numpy(), out)
    assert out.dtype == np.float32


def test_photo_to_condition_matches_tone_map_of_the_decoded_photo():
    """An 8-bit sRGB photo fed directly equals the conditioning image of the radiance it encodes
    (decoded by the standard's formula here) to float rounding, for every code; masked pixels
    are -1 like a render's background."""
    codes = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    mask = np.ones((16, 16), bool)
    mask[0, :4] = False
    photo = normalise.photo_to_condition(codes, mask)
    rendered = normalise.tone_map(srgb_decode(codes / 255.0))
    np.testing.assert_allclose(photo[mask], rendered[mask], atol=2e-6)
    assert (photo[~mask] == -1.0).all()
    assert photo.min() == -1.0 and photo.max() == 1.0
