"""experiments/gains.py on hand-made people whose gains are known by construction: the controls
read exactly 1, 0 and depth-only, a half-copying denoiser reads 0.5, and the type swap separates a
denoiser that reads normals from one that derives them from depth."""
from __future__ import annotations

import pytest
import torch

from experiments import gains
from model.config import DiffusionConfig
from model.diffusion import Diffusion
from model.normalise import ALBEDO, DEPTHS, NORMALS

H = W = 6
DIFFUSION = Diffusion(DiffusionConfig(schedule="cosine"))
NORMAL_PER_DEPTH = 0.5      # the pack's back normals change by this times its depth change


def _people():
    """Backs: albedo -0.6 (blue) / +0.6 (red) on the left half; back depth 0 (plain) / -0.4 (pack)
    on a 2x2 block, back normals there 0.5 x the depth change; everything else shared."""
    x0, image = {}, {}
    for name in ("plain_blue", "plain_red", "pack_blue", "pack_red"):
        shape, colour = name.split("_")
        x = torch.zeros(1, 14, H, W)
        x[:, ALBEDO[0]] = 0.2
        x[:, ALBEDO[1], :, :3] = -0.6 if colour == "blue" else 0.6
        depth = -0.4 if shape == "pack" else 0.0
        x[:, DEPTHS[1], 2:4, 2:4] = depth
        x[:, NORMALS[1], 2:4, 2:4] = NORMAL_PER_DEPTH * depth
        x0[name], image[name] = x, torch.zeros(1, 3, H, W)
    mask = torch.ones(1, 1, H, W)
    mask[..., 0, 0] = 0      # a background pixel: never noised, never counted
    return x0, image, mask


def _run(denoise, swap="person"):
    x0, image, mask = _people()
    return gains.gains(denoise, DIFFUSION, x0, image, mask, steps=(50, 300, 700), draws=3, swap=swap)


def test_controls_read_one_zero_and_depth_only_under_both_swaps():
    x0, image, mask = _people()
    result = gains.instrument({}, DIFFUSION, x0, image, mask, steps=(50, 300, 700), draws=3)
    assert gains.controls_hold(result) == []
    assert result["copy_depth"]["type"]["depth"]["300"] == pytest.approx(1.0, abs=1e-5)
    assert result["copy_depth"]["person"]["normals"]["700"] == pytest.approx(0.0, abs=1e-6)


def test_a_broken_control_is_reported_with_its_type_and_t():
    x0, image, mask = _people()
    result = gains.instrument({}, DIFFUSION, x0, image, mask, steps=(100,), draws=2)
    result["ignore"]["type"]["colour"]["100"] = 0.3
    assert gains.controls_hold(result) == ["control ignore (type swap): colour gain at t = 100 is 0.3000, expected 0.0"]


def test_half_a_copy_reads_one_half_at_every_t():
    copy = gains.controls(DIFFUSION)["copy"]
    result = _run(lambda x_t, image, t: 0.5 * copy(x_t, image, t) + 0.1)
    for kind in gains.TYPES:
        assert all(v == pytest.approx(0.5, abs=1e-5) for v in result[kind].values()), (kind, result[kind])


def test_normals_derived_from_depth_follow_the_person_swap_and_not_the_type_swap():
    copy = gains.controls(DIFFUSION)["copy"]

    def normals_from_depth(x_t, image, t):
        out = torch.zeros_like(x_t)
        depth = copy(x_t, image, t)[:, DEPTHS[1]]
        out[:, DEPTHS[1]] = depth
        out[:, NORMALS[1]] = NORMAL_PER_DEPTH * depth.expand(-1, 3, -1, -1)   # normals read off the depth
        return out

    person, swapped = _run(normals_from_depth), _run(normals_from_depth, swap="type")
    assert person["normals"]["50"] == pytest.approx(1.0, abs=1e-5)
    assert swapped["normals"]["50"] == pytest.approx(0.0, abs=1e-6)
    assert person["depth"]["300"] == pytest.approx(1.0, abs=1e-5) and person["colour"]["300"] == 0.0


def test_people_that_do_not_differ_in_a_type_are_refused():
    x0, image, mask = _people()
    x0["pack_blue"], x0["pack_red"] = x0["plain_blue"], x0["plain_red"]
    with pytest.raises(ValueError, match="do not differ in back depth"):
        gains.gains(gains.controls(DIFFUSION)["copy"], DIFFUSION, x0, image, mask, steps=(100,), draws=1)
    with pytest.raises(ValueError, match="swap must be"):
        gains.gains(gains.controls(DIFFUSION)["copy"], DIFFUSION, x0, image, mask, swap="pixel")
