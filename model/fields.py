"""The point-wise networks of DiffHuman (Sec. 3.1): the image-conditioned SDF/albedo field f and the shading net s.

    field = ConditionedField(f, features, K, z_ref)   # f^(t)(p; g^(t)(x_t, I)) for one batch of images
    d, albedo = field(points_cam)                     # under torch.no_grad() for sphere tracing / marching cubes
    d, albedo, grad = field.sdf_and_gradient(points)  # grad = dd/dp, differentiable (normal and Eikonal losses)
    shading = s(normals, light, t_emb)                # C = A^F * shading (Sec. 3.2)

Units. Points enter in the camera frame in metres (OpenCV axes, docs/format.md "Camera"). f sees them
normalised as in model.normalise: p_n = (p - [0, 0, z_ref]) / SCENE_HALF_EXTENT_M, so the origin of f's space
is the scan centre and [-1, 1]^3 is the scene volume rays are traced through (independent of how x0
normalises depth, model.normalise). d is in those
normalised units: a ray may step d * SCENE_HALF_EXTENT_M metres, and a true SDF has |dd/dp| = 1 /
SCENE_HALF_EXTENT_M with p in metres.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from model.config import NetworkConfig
from model.normalise import SCENE_HALF_EXTENT_M


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


class PositionalEncoding(nn.Module):
    """NeRF's encoding p -> [p, sin(2^k pi p), cos(2^k pi p)] for k < frequencies; (..., 3) -> (..., dim)."""

    def __init__(self, frequencies: int, in_dim: int = 3):
        super().__init__()
        self.in_dim, self.frequencies = in_dim, frequencies
        self.dim = in_dim * (1 + 2 * frequencies)
        self.register_buffer("scales", math.pi * 2.0 ** torch.arange(frequencies, dtype=torch.float64),
                             persistent=False)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        scaled = (p[..., None, :] * self.scales.to(p.dtype)[:, None]).flatten(-2)   # (..., frequencies * 3)
        return torch.cat([p, torch.sin(scaled), torch.cos(scaled)], dim=-1)


def project(points_cam: torch.Tensor, K: torch.Tensor, orthographic: bool = False) -> torch.Tensor:
    """Camera-frame points (B, N, 3) -> OpenCV pixel coordinates uv (B, N, 2), pixel centres at integers.

    Perspective: u = fx x / z + cx, v = fy y / z + cy. Orthographic (dataprep.render.cameras.orthographic):
    u = fx x + cx, v = fy y + cy. z is clamped to 1e-6 so points behind the camera land far outside the image
    (zero features) instead of producing inf.
    """
    if orthographic:
        points_cam = torch.cat([points_cam[..., :2], torch.ones_like(points_cam[..., 2:])], dim=-1)
    uvw = points_cam @ K.transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:].clamp_min(1e-6)


def sample_features(feature_map: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of feature_map (B, C, H, W) at pixel coordinates uv (B, N, 2) -> (B, N, C); 0 outside.

    align_corners=True maps [-1, 1] to the centres of the first and last pixels, i.e. u in [0, W - 1], which
    is exactly the pixel-centres-at-integers convention. Computed in the wider of the two dtypes so that a
    bf16 feature map does not round the coordinates (bf16 holds ~3 significant digits).
    """
    _, _, height, width = feature_map.shape
    dtype = torch.promote_types(feature_map.dtype, uv.dtype)
    scale = torch.tensor([2.0 / (width - 1), 2.0 / (height - 1)], dtype=dtype, device=uv.device)
    grid = (uv.to(dtype) * scale - 1.0)[:, :, None, :]                           # (B, N, 1, 2)
    out = F.grid_sample(feature_map.to(dtype), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out[..., 0].transpose(1, 2)                                           # (B, C, N, 1) -> (B, N, C)


class SharpSoftplus(nn.Module):
    """Softplus(beta) (IDR's beta = 100) that never produces subnormal floats.

    For x below about -0.87, softplus_100(x) = log(1 + e^(100 x)) / 100 is under float32's smallest
    normal number (1.2e-38), and about a fifth of f's hidden units sit there. Arithmetic on subnormals
    takes a microcode assist on Intel CPUs: on a
    2-core Xeon the matrix products and backward passes that read those outputs made a tiny training
    step 1.5-1.8x slower (benchmarks/denormals.py; docs/ambiguity.md, "What differs between machines").
    Clamping the input at FLOOR changes the output by less than exp(100 FLOOR) / 100 = 9e-29 and the
    gradient by less than 9e-27 (the true values there), far below float32's resolution of the sums
    they feed: the weights after 30 training steps are bit-identical to torch's Softplus(100).
    (torch's log1p still slows down on arguments below ~1e-13 unless subnormals are flushed; a floor
    of -0.2 avoids that too and is ~15% faster again, but it drops gradients large enough to change
    the weights, so every measured result would move.) Written by hand because torch's flush-to-zero
    (set_flush_denormal) sets the calling thread only, not its OpenMP workers.
    """

    FLOOR = -0.6     # input clamp (for beta = 100: 100 * FLOOR = -60, exp(-60) = 8.8e-27)

    def __init__(self, beta: float):
        super().__init__()
        self.beta = beta

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.softplus(x.clamp(min=self.FLOOR * 100.0 / self.beta), beta=self.beta)


class SDFField(nn.Module):
    """f: (normalised point, pixel-aligned feature) -> (SDF d, albedo a in [0, 1]).

    An IDR-style MLP (Yariv et al. 2020, https://arxiv.org/abs/2003.09852): Softplus(beta=100) layers, the
    input re-injected at the middle layer (DeepSDF), and geometric initialisation (Atzmon & Lipman, SAL,
    https://arxiv.org/abs/1911.10414) so that at init d(p) ~ |p| - init_radius: a sphere around the scan
    centre, inside the view frustum, from which sphere tracing finds a surface on the first step.
    """

    XYZ_GAIN = 10.0        # geometric init: scale of the xyz input weights relative to SAL (see geometric_init)
    FIT_POINTS = 8192      # geometric init: points of [-1, 1]^3 the SDF output row is fitted on

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.pe = PositionalEncoding(cfg.pe_frequencies)
        self.feature_dim, self.init_radius = cfg.feature_dim, cfg.init_radius
        self.in_dim = self.pe.dim + cfg.feature_dim
        self.skip = cfg.f_layers // 2 if cfg.f_layers >= 2 else None    # the layer that re-reads the input
        self.layers = nn.ModuleList()
        for i in range(cfg.f_layers):
            fan_in = self.in_dim if i == 0 else cfg.f_hidden + (self.in_dim if i == self.skip else 0)
            self.layers.append(nn.Linear(fan_in, cfg.f_hidden))
        self.out = nn.Linear(cfg.f_hidden, 1 + 3)                          # d, albedo logits
        self.act = SharpSoftplus(beta=100)
        self.geometric_init()

    @torch.no_grad()
    def geometric_init(self) -> None:
        """SAL/IDR init, then the SDF row of the last layer fitted to |p| - init_radius.

        SAL: hidden weights N(0, 2 / fan_out), biases 0, the last layer averaging the hidden units (mean
        sqrt(pi / fan_in)), so d ~ |xyz| - r. Every input column except the raw xyz (the sin/cos of the
        encoding and the image feature) starts at zero, as IDR does for its encoding: d starts independent of
        the image and of the high frequencies. Those weights still receive gradients, so f (and g through it)
        starts using the image after the first optimiser step.

        Two corrections make the sphere accurate at our sizes. (1) Normalised points are O(0.3) while
        Softplus(100) bends over 0.01 (IDR's scenes are O(1)), so the xyz weights get XYZ_GAIN x the SAL std
        to put the units in their ReLU-like regime, and the last layer divides by it. (2) SAL's closed form
        holds for infinitely wide ReLU nets; with 64 units it is ~20% off. So the SDF row is then solved by
        ridge regression (pulled towards SAL's weights) on points of the normalised cube [-1, 1]^3.
        """
        for i, layer in enumerate(self.layers):
            nn.init.normal_(layer.weight, 0.0, math.sqrt(2.0 / layer.out_features))
            nn.init.zeros_(layer.bias)
            if i == 0 or i == self.skip:
                inputs = layer.weight[:, layer.in_features - self.in_dim:]     # the columns that read x0
                inputs[:, :3] *= self.XYZ_GAIN
                inputs[:, 3:] = 0.0
        nn.init.normal_(self.out.weight[:1], math.sqrt(math.pi / self.out.in_features) / self.XYZ_GAIN, 1e-4)
        nn.init.constant_(self.out.bias[:1], -self.init_radius)
        # Albedo logits start near 0: mid-grey everywhere, without disturbing the sphere.
        nn.init.normal_(self.out.weight[1:], 0.0, 1e-2)
        nn.init.zeros_(self.out.bias[1:])

        device = self.out.weight.device
        p = torch.rand(self.FIT_POINTS, 3, device=device) * 2.0 - 1.0
        hidden = self.hidden(p, torch.zeros(self.FIT_POINTS, self.feature_dim, device=device)).double()
        design = torch.cat([hidden, torch.ones_like(hidden[:, :1])], dim=1)             # (N, fan_in + 1)
        w_sal = torch.cat([self.out.weight[0], self.out.bias[:1]]).double()
        residual = (p.norm(dim=-1) - self.init_radius).double() - design @ w_sal
        gram = design.T @ design
        ridge = 1e-4 * gram.diagonal().mean() * torch.eye(len(gram), dtype=gram.dtype, device=device)
        w = w_sal + torch.linalg.solve(gram + ridge, design.T @ residual)
        self.out.weight[0] = w[:-1].to(self.out.weight.dtype)
        self.out.bias[0] = w[-1].to(self.out.bias.dtype)

    def hidden(self, p: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        """p: (..., 3), feature: (..., feature_dim) -> last hidden layer (..., f_hidden)."""
        x0 = torch.cat([self.pe(p), feature.to(p.dtype)], dim=-1)
        x = x0
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                # IDR's 1/sqrt(2) keeps the activation scale of the concatenation near that of one part.
                x = torch.cat([x, x0], dim=-1) / math.sqrt(2.0)
            x = self.act(layer(x))
        return x

    def forward(self, p: torch.Tensor, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """p: (..., 3) normalised points, feature: (..., feature_dim) -> d (...), albedo (..., 3)."""
        out = self.out(self.hidden(p, feature))
        return out[..., 0], torch.sigmoid(out[..., 1:])


class ConditionedField:
    """f bound to one batch of feature maps and cameras: camera-frame points (metres) -> (d, albedo).

    features: (B, feature_dim, H, W) from g; K: (B, 3, 3); z_ref: (B,) camera-frame depth of the scan centre
    in metres (model.normalise.reference_depth); orthographic for dataprep's orthographic cameras. Not an
    nn.Module: it holds activations, and its only parameters are f's.
    """

    def __init__(self, field: SDFField, features: torch.Tensor, K: torch.Tensor, z_ref: torch.Tensor,
                 orthographic: bool = False):
        self.field, self.features, self.K, self.orthographic = field, features, K, orthographic
        self.z_ref = torch.as_tensor(z_ref, device=features.device).reshape(-1)     # (B,) or (1,) for all

    def normalise(self, points_cam: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) metres -> (B, N, 3) normalised units around the scan centre."""
        centre = torch.zeros_like(points_cam[:, :1, :])
        centre[..., 2] = self.z_ref.to(points_cam.dtype)[:, None]
        return (points_cam - centre) / SCENE_HALF_EXTENT_M

    def __call__(self, points_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points_cam: (B, N, 3) metres -> d (B, N) normalised units, albedo (B, N, 3) in [0, 1]."""
        uv = project(points_cam, self.K.to(points_cam.dtype), self.orthographic)
        feature = sample_features(self.features, uv)
        return self.field(self.normalise(points_cam), feature)

    def sdf_and_gradient(self, points_cam: torch.Tensor):
        """points_cam: (B, N, 3) -> d (B, N), albedo (B, N, 3), grad = dd/dpoints_cam (B, N, 3) per metre.

        With grad mode on, grad keeps its graph (create_graph) so normal and Eikonal losses train f and g,
        and points that themselves depend on the parameters (differentiable sphere-tracing hits) stay in the
        graph. Under torch.no_grad() it still returns the gradient (e.g. mesh vertex normals), detached.
        The sampled feature is a function of the point too (through the projection), so grad includes it.
        """
        keep_graph = torch.is_grad_enabled()
        with torch.enable_grad():
            if not points_cam.requires_grad:
                points_cam = points_cam.detach().requires_grad_(True)
            d, albedo = self(points_cam)
            # Each d depends only on its own point, so the gradient of the sum is the per-point gradient.
            (grad,) = torch.autograd.grad(d, points_cam, torch.ones_like(d), create_graph=keep_graph)
        if not keep_graph:
            d, albedo = d.detach(), albedo.detach()
        return d, albedo, grad


class ShadingNet(nn.Module):
    """s^(t)(n, l(I)): per-pixel/point shading coefficient (..., 3) >= 0, so that C = A ⊙ s (Sec. 3.2).

    Inputs: normals (B, ..., 3) (e.g. (B, H, W, 3) images or (B, N, 3) points), the light code l (B, light_dim)
    and g's timestep embedding t_emb (B, time_dim) (FeatureNet.forward returns it), broadcast over the
    middle dims. Two hidden SiLU layers of s_hidden.
    """

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(3 + cfg.light_dim + cfg.time_dim, cfg.s_hidden), nn.SiLU(),
            nn.Linear(cfg.s_hidden, cfg.s_hidden), nn.SiLU(),
            nn.Linear(cfg.s_hidden, 3),
        )
        # softplus(0.5413) = 1: start as "shaded colour = albedo" rather than at an arbitrary brightness.
        nn.init.constant_(self.net[-1].bias, math.log(math.e - 1.0))

    def forward(self, normal: torch.Tensor, light: torch.Tensor, t_emb: torch.Tensor) -> torch.Tensor:
        """normal (B, ..., 3), light (B, L), t_emb (B, T) -> shading (B, ..., 3) >= 0."""
        batch, middle = normal.shape[0], normal.shape[1:-1]
        context = torch.cat([light, t_emb], dim=-1).to(normal.dtype)
        context = context.view(batch, *([1] * len(middle)), -1).expand(batch, *middle, -1)
        return F.softplus(self.net(torch.cat([normal, context], dim=-1)))
