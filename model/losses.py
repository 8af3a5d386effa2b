"""The training objective: the paper's supplementary loss table, one small function per term.

    L = 1.0 L_VLB^render + 1.0 L_VLB^generate + 1.0 L_shaded^render + 1.0 L_shaded^generate
      + 1.0 on-surface SDF + 0.2 on-surface albedo + 0.2 on-surface normals
      + 0.2 near-surface in/out (BCE) + 0.2 near-surface albedo + 0.05 Eikonal
      + 0.2 mask (not in the paper's table; IDR's, on the render patch's rays that get no other term)

The two L_VLB terms are means over foreground pixels of a per-channel weighted sum
(``x0_channel_weights``: by default albedo, normals and depth weigh a third each, whatever their
channel counts); the shaded terms compare the sRGB encoding of the linear shaded colour
C = A ⊙ s with the sRGB conditioning image; 3D terms are means over points. docs/model.md maps
each term to the paper's equation.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from .config import Config
from .diffusion import Diffusion
from .normalise import ALBEDO, DEPTHS, NORMALS, SCENE_HALF_EXTENT_M, TYPES, X0_CHANNELS, observed_channels
from .tracing import pixel_rays

if TYPE_CHECKING:   # the objective takes the networks; they never need the objective
    from .diffhuman import DiffHuman

TERMS = ("vlb_render", "vlb_generate", "shaded_render", "shaded_generate", "surface_sdf", "surface_albedo",
         "surface_normal", "near_inout", "near_albedo", "eikonal", "mask")
MASK_SAMPLES = 32   # points per ray at which the mask term looks for the ray's smallest SDF


def x0_channel_weights(obs) -> torch.Tensor:
    """(14,) weights of the x0 losses' channels, summing to 1 over the observed channels.

    "type": each observed type (albedo, normals, depth; front and back together) weighs the same,
    split evenly over its channels, so the 2 depth channels count as much as the 6 albedo ones.
    "channel": every observed channel the same (the first wave: depth was 2/14 of the loss).
    ``depth_loss_weight`` then scales the depth channels (1: as above). With depth over a smaller
    unit, (unit / 0.25 m)^2 gives back the squared errors of depth over 0.25 m: the unit sets how
    clearly x_t shows depth, this weight what depth errors cost (docs/ambiguity.md)."""
    keep = observed_channels(obs)
    weights = torch.zeros(X0_CHANNELS)
    if obs.loss_average == "channel":
        weights[torch.from_numpy(keep)] = 1.0 / keep.sum()
    else:
        groups = [[c for s in slices for c in range(s.start, s.stop) if keep[c]] for slices in TYPES.values()]
        groups = [g for g in groups if g]
        for group in groups:
            weights[group] = 1.0 / (len(groups) * len(group))
    for s in DEPTHS:
        weights[s] *= obs.depth_loss_weight
    return weights


def masked_x0_mse(prediction, target, mask, weights, example_weight=None):
    """sum_c weights[c] * (mean squared error of channel c over the pixels where mask > 0).
    prediction/target (B, ..., 14) channels-last, mask (B, ...). ``example_weight`` (B,) scales
    each example's squared errors (a weighting over t); the mean still divides by the pixel count."""
    weight = mask.to(prediction.dtype).unsqueeze(-1)
    count = weight.sum().clamp(min=1.0)
    if example_weight is not None:
        weight = weight * example_weight.to(weight).view(-1, *([1] * (weight.dim() - 1)))
    dims = tuple(range(prediction.dim() - 1))
    per_channel = ((prediction - target) ** 2 * weight).sum(dims) / count
    return (per_channel * weights.to(per_channel)).sum()


def timestep_weight(diffusion: Diffusion, t, cfg) -> torch.Tensor | None:
    """Per-example weight of the x0 losses at timestep t (B,), or None for the paper's uniform one.
    "min_snr": min(SNR_t, gamma) / gamma with SNR_t = abar_t / (1 - abar_t) (Hang et al. 2023, for
    x0-prediction), so the nearly pure-noise steps, where only the mean can be predicted, weigh
    less than those where x_t still shows the sample's modes. Never for the deterministic ablation
    (its t is always T, where the weight would be ~0)."""
    dc = cfg.diffusion
    if dc.loss_weighting == "none" or dc.deterministic:
        return None
    abar = diffusion.abar(t)
    return (abar / (1 - abar)).clamp(max=dc.min_snr_gamma) / dc.min_snr_gamma


def masked_mse(prediction, target, mask):
    """Mean squared error over the pixels (or rays) where mask > 0, averaged over channels.
    prediction/target (B, ..., C) channels-last, mask (B, ...)."""
    weight = mask.to(prediction.dtype).unsqueeze(-1)
    count = weight.sum() * prediction.shape[-1]
    return ((prediction - target) ** 2 * weight).sum() / count.clamp(min=1.0)


def surface_sdf_loss(d):                      # on-surface points lie on the zero level set
    return d.abs().mean()


def albedo_loss(predicted01, target01):      # L1 on albedo in [0, 1]
    return (predicted01 - target01).abs().mean()


def normal_loss(grad, target):                # 1 - cos between the SDF gradient and the true normal
    return (1.0 - F.cosine_similarity(grad, target, dim=-1)).mean()


def inout_loss(d, inside, sharpness):         # BCE on sign: inside (label 1) where d < 0
    return F.binary_cross_entropy_with_logits(-sharpness * d, inside)


def eikonal_loss(grad):                       # |grad f| = 1 everywhere (Gropp et al. 2020)
    return ((grad.norm(dim=-1) - 1.0) ** 2).mean()


def shading_inputs(x0_like):
    """Front albedo in [0, 1] and unit front normals (channels-last) from an x0-like tensor."""
    albedo = (x0_like[..., ALBEDO[0]] + 1) / 2
    normals = F.normalize(x0_like[..., NORMALS[0]], dim=-1)
    return albedo, normals


def mask_loss(sdf, K, z_ref, uv, inside, rays, sharpness):
    """IDR's mask term (Yariv et al. 2020, eq. 7) on the rays where ``rays`` is True: BCE between
    the ray's smallest SDF value d* and the true mask, logit -sharpness * d*, so a ray outside the
    mask pushes the surface off it and a ray in the mask that missed pulls the surface onto it.
    d* is found among MASK_SAMPLES points evenly spaced through the traced volume (no gradient) and
    re-evaluated there with one. sdf: (B, N, 3) camera points -> (B, N); K (B, 3, 3); z_ref (B,);
    uv (B, R, 2); inside/rays (B, R) bool. Returns 0 when no ray is selected."""
    if not rays.any():
        return uv.new_zeros(())
    directions = pixel_rays(K, uv)
    b, r, _ = directions.shape
    z = z_ref.view(-1, 1, 1) + SCENE_HALF_EXTENT_M * torch.linspace(-1, 1, MASK_SAMPLES, device=uv.device)
    t = z / directions[..., 2:3]                                                 # (B, R, S)
    with torch.no_grad():
        d = sdf((t[..., None] * directions[:, :, None, :]).reshape(b, -1, 3)).view(b, r, MASK_SAMPLES)
        t_min = t.gather(-1, d.argmin(-1, keepdim=True))
    d_min = sdf(t_min * directions)                                              # (B, R)
    logits = -sharpness * d_min[rays]
    return F.binary_cross_entropy_with_logits(logits, inside[rays].to(logits.dtype))


def channels_last(x):
    return x.permute(0, 2, 3, 1)


def foreground_patches(mask, patch: int, count: int, generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates (B, count * patch^2, 2) of ``count`` patch x patch windows per example,
    each centred on a random foreground pixel (clamped inside the image), and their (rows, cols)."""
    b, _, h, w = mask.shape
    rows, cols = [], []
    for i in range(b):
        fg = torch.nonzero(mask[i, 0] > 0)
        if len(fg) == 0:
            fg = torch.tensor([[h // 2, w // 2]])
        picks = fg[torch.randint(len(fg), (count,), generator=generator)]
        r0 = (picks[:, 0] - patch // 2).clamp(0, h - patch)
        c0 = (picks[:, 1] - patch // 2).clamp(0, w - patch)
        grid = torch.arange(patch)
        rows.append((r0[:, None, None] + grid[None, :, None]).expand(-1, patch, patch).reshape(-1))
        cols.append((c0[:, None, None] + grid[None, None, :]).expand(-1, patch, patch).reshape(-1))
    return torch.stack(rows), torch.stack(cols)


def gather_pixels(image_cl, rows, cols):
    """image (B, H, W, C) at (B, R) rows/cols -> (B, R, C)."""
    batch = torch.arange(image_cl.shape[0], device=image_cl.device)[:, None]
    return image_cl[batch, rows, cols]


def deterministic_input(like: torch.Tensor, diffusion: Diffusion) -> tuple[torch.Tensor, torch.Tensor]:
    """x_t = 0 everywhere and t = T: what the deterministic ablation sees at training and test time."""
    return torch.zeros_like(like), torch.full((like.shape[0],), diffusion.T, dtype=torch.long, device=like.device)


def training_losses(model: "DiffHuman", batch: dict, diffusion: Diffusion, cfg: Config,
                    generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Every term of the loss table for one batch (unweighted), keyed as in TERMS."""
    x0, mask, image, K, z_ref = (batch[k] for k in ("x0", "mask", "image", "K", "z_ref"))
    b = x0.shape[0]
    device = x0.device
    t = diffusion.sample_t(b, generator).to(device)
    noise = torch.randn(x0.shape, generator=generator).to(device)
    observed = model.observed.view(1, -1, 1, 1)          # channels outside the observation set stay BACKGROUND
    x0 = torch.where(observed, x0, torch.zeros_like(x0))
    x_t = diffusion.q_sample(x0, t, mask * observed, noise)
    if cfg.diffusion.deterministic:
        # The deterministic ablation of the same networks and losses: the observation set is never
        # an input, so the model can only learn one answer per image (the paper's PHORHUM baseline).
        x_t, t = deterministic_input(x0, diffusion)
    condition = image
    if cfg.diffusion.cond_dropout > 0:  # classifier-free guidance: sometimes no image at all
        drop = torch.rand(b, generator=generator).to(device) < cfg.diffusion.cond_dropout
        condition = torch.where(drop.view(-1, 1, 1, 1), torch.zeros_like(image), image)

    use_bf16 = cfg.train.bf16 and device.type == "cuda"
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_bf16):
        features, light, t_emb = model.features(x_t, condition, t)
        x0_bar = model.generate(features, t)
    features, light, t_emb, x0_bar = features.float(), light.float(), t_emb.float(), x0_bar.float()

    fg = mask[:, 0] > 0
    x0_cl, image01 = channels_last(x0), (channels_last(image) + 1) / 2
    weights = x0_channel_weights(cfg.observations).to(device)
    per_t = timestep_weight(diffusion, t, cfg)
    losses = {"vlb_generate": masked_x0_mse(channels_last(x0_bar), x0_cl, fg, weights, per_t)}
    albedo_bar, normals_bar = shading_inputs(channels_last(x0_bar))
    shaded_bar = model.shade_srgb(albedo_bar, normals_bar, light, t_emb)
    losses["shaded_generate"] = masked_mse(shaded_bar, image01, fg)

    # render: sphere-trace random foreground patches (paper: 32x32) of the implicit surface.
    rc = cfg.render
    rows, cols = foreground_patches(mask, rc.patch, rc.patches_per_example, generator)
    rows, cols = rows.to(device), cols.to(device)
    uv = torch.stack([cols, rows], dim=-1).to(x0.dtype)  # OpenCV pixel coordinates (u = column)
    field = model.field(features, K, z_ref)
    x0_hat, hit_front, hit_back, albedo_hat, normals_hat = model.render_pixels(field, K, z_ref, uv)
    patch_fg = gather_pixels(fg.unsqueeze(-1).float(), rows, cols)[..., 0] > 0
    losses["vlb_render"] = masked_x0_mse(x0_hat, gather_pixels(x0_cl, rows, cols), patch_fg & hit_front & hit_back,
                                         weights, per_t)
    shaded_hat = model.shade_srgb(albedo_hat, normals_hat, light, t_emb)
    losses["shaded_render"] = masked_mse(shaded_hat, gather_pixels(image01, rows, cols), patch_fg & hit_front)
    # Rays that miss inside the mask or lie outside it: no term above reaches them.
    losses["mask"] = mask_loss(lambda p: field(p)[0], K, z_ref, uv, patch_fg, ~(patch_fg & hit_front),
                               cfg.loss.inout_sharpness) if cfg.loss.mask > 0 else x0.new_zeros(())

    # Deterministic 3D losses on the ground-truth point samples (camera frame, metres).
    d_s, a_s, grad_s = field.sdf_and_gradient(batch["surface_xyz"])
    d_n, a_n, grad_n = field.sdf_and_gradient(batch["near_xyz"])
    lc = cfg.loss
    losses["surface_sdf"] = surface_sdf_loss(d_s)
    losses["surface_albedo"] = albedo_loss(a_s, batch["surface_albedo"])
    losses["surface_normal"] = normal_loss(grad_s, batch["surface_normal"])
    losses["near_inout"] = inout_loss(d_n, batch["near_inside"], lc.inout_sharpness)
    losses["near_albedo"] = albedo_loss(a_n, batch["near_albedo"])
    losses["eikonal"] = eikonal_loss(torch.cat([grad_s, grad_n], dim=1))
    return losses


class Objective(nn.Module):
    """The model with its training objective, as the one module DistributedDataParallel wraps:
    one forward (every loss term) and one backward per step. Its parameters are the model's."""

    def __init__(self, model: "DiffHuman", diffusion: Diffusion, cfg: Config):
        super().__init__()
        self.model, self.diffusion, self.cfg = model, diffusion, cfg

    def forward(self, batch: dict, generator: torch.Generator) -> dict[str, torch.Tensor]:
        return training_losses(self.model, batch, self.diffusion, self.cfg, generator)


def weighted_total(losses: dict[str, torch.Tensor], cfg: Config) -> torch.Tensor:
    return sum(getattr(cfg.loss, name) * value for name, value in losses.items())
