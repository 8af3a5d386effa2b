"""Each loss term is ~0 for a perfect prediction and clearly positive for a wrong one."""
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
