"""Each loss term is ~0 for a perfect prediction and clearly positive for a wrong one; the x0
weights by hand; the mask term against a ball's closed-form SDF and finite differences."""
import math

import pytest
import torch

from model import losses


def test_masked_mse_ignores_background_and_counts_channels():
    target = torch.zeros(1, 2, 2, 3)
    prediction = target.clone()
    prediction[0, 0, 0] = 2.0           # foreground pixel off by 2 in every channel
    prediction[0, 1, 1] = 100.0         # background pixel: must not count
    mask = torch.tensor([[[True, True], [True, False]]])
    assert losses.masked_mse(target, target, mask) == 0
    assert abs(losses.masked_mse(prediction, target, mask).item() - 4.0 * 3 / (3 * 3)) < 1e-6  # 3 fg pixels x 3 channels


def test_3d_terms_zero_when_right_positive_when_wrong():
    torch.manual_seed(0)
    normals = torch.nn.functional.normalize(torch.randn(1, 50, 3), dim=-1)
    assert losses.surface_sdf_loss(torch.zeros(1, 50)) == 0
    assert losses.surface_sdf_loss(torch.full((1, 50), 0.1)).item() > 0.09
    albedo = torch.rand(1, 50, 3)
    assert losses.albedo_loss(albedo, albedo) == 0
    assert losses.albedo_loss(1 - albedo, albedo) > 0.1
    assert losses.normal_loss(normals, normals).abs() < 1e-6
    assert losses.normal_loss(-normals, normals).item() > 1.9          # opposite: 1 - cos = 2
    assert losses.eikonal_loss(3 * normals).item() > 3.9                # |grad| = 3: (3 - 1)^2 = 4
    assert losses.eikonal_loss(normals).item() < 1e-10


def test_inout_bce_is_small_for_confident_right_signs_and_large_for_wrong_ones():
    inside = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    d_right = torch.tensor([[-0.2, -0.3, 0.2, 0.4]])                  # negative inside, positive outside
    right = losses.inout_loss(d_right, inside, sharpness=50.0)
    wrong = losses.inout_loss(-d_right, inside, sharpness=50.0)
    assert right.item() < 1e-3 and wrong.item() > 5.0


def test_foreground_patches_stay_in_the_image_and_touch_the_foreground():
    mask = torch.zeros(2, 1, 20, 30)
    mask[0, 0, 2:5, 25:29] = 1          # near the top-right corner: patches must be clamped
    mask[1, 0, 10, 10] = 1
    rows, cols = losses.foreground_patches(mask, patch=8, count=3, generator=torch.Generator().manual_seed(0))
    assert rows.shape == (2, 3 * 64) and cols.shape == (2, 3 * 64)
    assert rows.min() >= 0 and rows.max() < 20 and cols.min() >= 0 and cols.max() < 30
    for i in range(2):
        assert mask[i, 0, rows[i], cols[i]].sum() > 0


class _Obs:
    def __init__(self, albedo=True, normals=True, depth=True, back=True, loss_average="type", depth_loss_weight=1.0):
        self.albedo, self.normals, self.depth, self.back = albedo, normals, depth, back
        self.loss_average, self.depth_loss_weight = loss_average, depth_loss_weight


def test_x0_channel_weights_by_hand():
    """Per type: each of albedo, normals, depth a third (the 2 depth channels 1/6 each, the 6 albedo
    channels 1/18 each); per channel: 1/14 each, as the first wave. Ablations reweigh what is left."""
    w = losses.x0_channel_weights(_Obs()).tolist()
    assert w[:12] == [pytest.approx(1 / 18)] * 12 and w[12:] == [pytest.approx(1 / 6)] * 2
    assert losses.x0_channel_weights(_Obs(loss_average="channel")).tolist() == [pytest.approx(1 / 14)] * 14
    no_depth = losses.x0_channel_weights(_Obs(depth=False)).tolist()
    assert no_depth[:12] == [pytest.approx(1 / 12)] * 12 and no_depth[12:] == [0, 0]
    front = losses.x0_channel_weights(_Obs(back=False))
    expected = torch.zeros(14)
    expected[0:3] = expected[6:9] = 1 / 9          # A^F, N^F: a third over 3 channels each
    expected[12] = 1 / 3                           # D^F
    torch.testing.assert_close(front, expected)
    assert float(losses.x0_channel_weights(_Obs(normals=False)).sum()) == pytest.approx(1.0)
    # depth_loss_weight scales the depth channels only: 1/16 of 1/6 each, the rest as before
    scaled = losses.x0_channel_weights(_Obs(depth_loss_weight=1 / 16)).tolist()
    assert scaled[:12] == [pytest.approx(1 / 18)] * 12 and scaled[12:] == [pytest.approx(1 / 96)] * 2


def test_masked_x0_mse_weighs_each_channel_over_the_foreground():
    target = torch.zeros(1, 2, 2, 14)
    prediction = target.clone()
    prediction[0, 0, 0, 12] = 2.0        # depth front off by 2 on one of 3 foreground pixels
    prediction[0, 0, 1, 0] = 3.0         # albedo R off by 3 on another
    prediction[0, 1, 1] = 100.0          # background: must not count
    mask = torch.tensor([[[True, True], [True, False]]])
    weights = losses.x0_channel_weights(_Obs())
    expected = (4.0 / 3) * (1 / 6) + (9.0 / 3) * (1 / 18)
    assert losses.masked_x0_mse(prediction, target, mask, weights).item() == pytest.approx(expected)
    # With equal channel weights it is masked_mse, the first wave's per-channel average.
    equal = losses.x0_channel_weights(_Obs(loss_average="channel"))
    assert losses.masked_x0_mse(prediction, target, mask, equal).item() == pytest.approx(
        losses.masked_mse(prediction, target, mask).item())


Z_REF, RADIUS = 3.0, 0.3                # a ball of 0.3 m around the scan centre, 3 m from the camera


def _ball(radius):
    """Exact SDF of the ball in f's normalised units (metres / SCENE_HALF_EXTENT_M)."""
    from model.normalise import SCENE_HALF_EXTENT_M
    centre = torch.tensor([0.0, 0.0, Z_REF], dtype=torch.float64)
    return lambda p: ((p - centre).norm(dim=-1) - radius) / SCENE_HALF_EXTENT_M


def _rays(offsets_m):
    """Pixel coordinates whose rays pass the ball's centre at the given perpendicular distances (m)."""
    f = 100.0
    K = torch.tensor([[[f, 0, 16.0], [0, f, 16.0], [0, 0, 1]]], dtype=torch.float64)
    # A ray through (u, 16) passes the centre at distance b = z_ref sin(atan(du / f)).
    du = [f * math.tan(math.asin(b / Z_REF)) for b in offsets_m]
    uv = torch.tensor([[[16.0 + d, 16.0] for d in du]], dtype=torch.float64)
    return K, uv


def test_mask_loss_is_idr_bce_of_the_smallest_sdf_on_the_ray():
    """Closed form: along a ray passing the centre at distance b the smallest SDF is b - r. The
    sampled minimum is within half a sample spacing of it (sqrt(b^2 + (h/2)^2) - r)."""
    from model.normalise import SCENE_HALF_EXTENT_M
    offsets = [0.0, 0.1, 0.5, 0.8]
    K, uv = _rays(offsets)
    z_ref = torch.tensor([Z_REF], dtype=torch.float64)
    rays = torch.ones(1, len(offsets), dtype=torch.bool)
    sharpness = 50.0
    spacing = 2 * SCENE_HALF_EXTENT_M / (losses.MASK_SAMPLES - 1)
    for inside_value in (True, False):
        inside = torch.full((1, len(offsets)), inside_value)
        got = [losses.mask_loss(_ball(RADIUS), K, z_ref, uv[:, i:i + 1], inside[:, i:i + 1], rays[:, i:i + 1],
                                sharpness).item() for i in range(len(offsets))]
        for b, value in zip(offsets, got):
            d_lo, d_hi = (b - RADIUS), (math.hypot(b, spacing / 2) - RADIUS)
            # BCE with logit -sharpness d: -log sigmoid(-s d) = log(1 + e^{s d}) inside, log(1 + e^{-s d}) outside.
            bce = lambda d: math.log1p(math.exp(sharpness * d)) if inside_value else math.log1p(math.exp(-sharpness * d))  # noqa: E731
            slack = 1e-5 * max(1.0, value)       # the rays are float32 (model.tracing)
            assert min(bce(d_lo), bce(d_hi)) - slack <= value <= max(bce(d_lo), bce(d_hi)) + slack, (b, inside_value)
    # No ray selected: exactly 0 (a patch entirely inside the mask whose rays all hit).
    assert losses.mask_loss(_ball(RADIUS), K, z_ref, uv, rays, ~rays, sharpness).item() == 0.0


def test_mask_loss_gradient_matches_finite_differences_and_pushes_the_right_way():
    K, uv = _rays([0.2, 0.5])             # one ray through the ball, one past it
    z_ref = torch.tensor([Z_REF], dtype=torch.float64)
    inside = torch.tensor([[False, True]])   # the first should be empty, the second covered
    rays = torch.ones(1, 2, dtype=torch.bool)
    radius = torch.tensor(RADIUS, dtype=torch.float64, requires_grad=True)
    loss = losses.mask_loss(_ball(radius), K, z_ref, uv, inside, rays, 20.0)
    (grad,) = torch.autograd.grad(loss, radius)
    eps = 1e-6
    plus = losses.mask_loss(_ball(RADIUS + eps), K, z_ref, uv, inside, rays, 20.0).item()
    minus = losses.mask_loss(_ball(RADIUS - eps), K, z_ref, uv, inside, rays, 20.0).item()
    assert grad.item() == pytest.approx((plus - minus) / (2 * eps), rel=1e-5)
    # Each ray alone: outside the mask a bigger ball costs more; in the mask it costs less.
    for i, sign in ((0, 1), (1, -1)):
        r = torch.tensor(RADIUS, dtype=torch.float64, requires_grad=True)
        (g,) = torch.autograd.grad(losses.mask_loss(_ball(r), K, z_ref, uv[:, i:i + 1], inside[:, i:i + 1],
                                                    rays[:, i:i + 1], 20.0), r)
        assert sign * g.item() > 0


def test_min_snr_weight_by_hand():
    """min(SNR_t, gamma) / gamma with SNR = abar / (1 - abar): 1 where x_t is clean, SNR / gamma where noisy."""
    import dataclasses

    from model.config import tiny
    from model.diffusion import Diffusion

    cfg = tiny()
    diffusion = Diffusion(cfg.diffusion)
    t = torch.tensor([1, 500, 1000])
    assert losses.timestep_weight(diffusion, t, cfg) is None                     # the paper: uniform
    snr_cfg = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, loss_weighting="min_snr"))
    abar = diffusion.alphas_cumprod[t - 1]
    expected = torch.clamp(abar / (1 - abar), max=5.0) / 5.0
    torch.testing.assert_close(losses.timestep_weight(diffusion, t, snr_cfg), expected.float())
    assert float(expected[0]) == 1.0 and float(expected[2]) < 1e-3
    det = dataclasses.replace(snr_cfg, diffusion=dataclasses.replace(snr_cfg.diffusion, deterministic=True))
    assert losses.timestep_weight(diffusion, t, det) is None
    # The weight scales each example's squared errors; the mean divides by all foreground pixels.
    prediction, target = torch.ones(2, 1, 2, 14), torch.zeros(2, 1, 2, 14)
    mask = torch.ones(2, 1, 2, dtype=torch.bool)
    w = losses.x0_channel_weights(_Obs())
    assert losses.masked_x0_mse(prediction, target, mask, w, torch.tensor([1.0, 0.0])).item() == pytest.approx(0.5)
