"""The two image-space networks of DiffHuman (Sec. 3.2-3.4): the feature U-Net g and the generator U-Net h.

    features, light, t_emb = g(x_t, image, t)    # g^(t)(x_t, I): pixel-aligned features, l(I), t-embedding
    x0_bar = h(features, t)                      # h^(t)(g^(t)(x_t, I)): the generated x0 estimate (Sec. 3.3)

Both are the same small DDPM-style U-Net (Ho et al. 2020, https://arxiv.org/abs/2006.11239): one residual
block per level with the timestep embedding added inside, stride-2 convs down, nearest + conv up, skip
concatenation. ``channels`` lists the encoder widths per level; there are len(channels) - 1 downsamplings,
so the image side must be divisible by 2 ** (len(channels) - 1).

The shading net s (model.fields.ShadingNet) is timestep-dependent too. Rather than a third embedding MLP it
takes g's embedded timestep ``t_emb`` (B, time_dim), which g.forward returns for that purpose.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from model.config import NetworkConfig
from model.normalise import X0_CHANNELS
IMAGE_CHANNELS = 3    # the conditioning image I


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding of integer timesteps, as in the Transformer and DDPM.

    t: (B,) integer (or float) timesteps -> (B, dim) float32, [cos | sin] over geometric frequencies
    from 1 to 1/max_period; an odd dim gets one zero column.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


class TimeMLP(nn.Module):
    """Integer timestep -> learned embedding (B, dim); each network owns one."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.net = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.net(timestep_embedding(t, self.dim))


def group_norm(channels: int) -> nn.GroupNorm:
    # 8 groups where possible; gcd keeps any width legal (e.g. 12 channels -> 4 groups).
    return nn.GroupNorm(math.gcd(8, channels), channels)


class ResBlock(nn.Module):
    """(GroupNorm, SiLU, conv3x3) twice, the timestep added between them, plus a (1x1-projected) skip."""

    def __init__(self, in_ch: int, out_ch: int, time_dim: int):
        super().__init__()
        self.norm1, self.conv1 = group_norm(in_ch), nn.Conv2d(in_ch, out_ch, 3, padding=1)
        self.time = nn.Linear(time_dim, out_ch)
        self.norm2, self.conv2 = group_norm(out_ch), nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.skip = nn.Conv2d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> torch.Tensor:
        """x: (B, in_ch, H, W), t_emb: (B, time_dim) -> (B, out_ch, H, W)."""
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.time(F.silu(t_emb))[:, :, None, None]
        h = self.conv2(F.silu(self.norm2(h)))
        return h + self.skip(x)


class Upsample(nn.Module):
    """Nearest x2 then conv3x3 (avoids the checkerboard of transposed convs)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class UNet(nn.Module):
    """Time-conditioned U-Net: (B, in_ch, H, W), t_emb (B, time_dim) -> (B, out_ch, H, W) and the bottleneck.

    Level i runs at H / 2**i with channels[i] features; the bottleneck is one more block at the last level.
    """

    def __init__(self, in_ch: int, out_ch: int, channels: tuple[int, ...], time_dim: int, field: str = "channels"):
        super().__init__()
        if len(channels) < 1:
            raise ValueError(f"NetworkConfig.{field} must list at least one level, got {channels!r}")
        self.channels, self.field = tuple(channels), field
        self.stem = nn.Conv2d(in_ch, channels[0], 3, padding=1)
        self.down_blocks = nn.ModuleList()
        self.downsample = nn.ModuleList()
        prev = channels[0]
        for i, ch in enumerate(channels):
            self.down_blocks.append(ResBlock(prev, ch, time_dim))
            if i < len(channels) - 1:
                self.downsample.append(nn.Conv2d(ch, ch, 3, stride=2, padding=1))
            prev = ch
        self.bottleneck = ResBlock(prev, prev, time_dim)
        # Decoder, deepest level first: concat that level's skip, one block, upsample to the next level.
        self.up_blocks = nn.ModuleList()
        self.upsample = nn.ModuleList()
        for i in reversed(range(len(channels))):
            self.up_blocks.append(ResBlock(prev + channels[i], channels[i], time_dim))
            if i > 0:
                self.upsample.append(Upsample(channels[i]))
            prev = channels[i]
        self.head = nn.Sequential(group_norm(prev), nn.SiLU(), nn.Conv2d(prev, out_ch, 3, padding=1))

    @property
    def divisor(self) -> int:
        return 2 ** (len(self.channels) - 1)

    def check_resolution(self, height: int, width: int, where: str = "NetworkConfig.resolution") -> None:
        if height % self.divisor or width % self.divisor:
            raise ValueError(f"{where}: image size {height}x{width} is not divisible by 2**(len(NetworkConfig."
                             f"{self.field}) - 1) = {self.divisor} ({self.field} = {self.channels})")

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B, in_ch, H, W), t_emb: (B, time_dim) -> out (B, out_ch, H, W), bottleneck (B, channels[-1], h, w)."""
        self.check_resolution(x.shape[-2], x.shape[-1], where="input")
        h = self.stem(x)
        skips = []
        for i, block in enumerate(self.down_blocks):
            h = block(h, t_emb)
            skips.append(h)
            if i < len(self.downsample):
                h = self.downsample[i](h)
        h = bottleneck = self.bottleneck(h, t_emb)
        for i, block in enumerate(self.up_blocks):
            h = block(torch.cat([h, skips.pop()], dim=1), t_emb)
            if i < len(self.upsample):
                h = self.upsample[i](h)
        return self.head(h), bottleneck


class FeatureNet(nn.Module):
    """g^(t)(x_t, I): pixel-aligned features for f, and the illumination code l(I) for s (Sec. 3.1-3.2).

    The light code is a linear map of g's global-average-pooled bottleneck, as in PHORHUM
    (Alldieck et al. 2022). forward also returns g's embedded timestep for the shading net s.
    """

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.time_mlp = TimeMLP(cfg.time_dim)
        self.unet = UNet(X0_CHANNELS + IMAGE_CHANNELS, cfg.feature_dim, cfg.g_channels, cfg.time_dim, "g_channels")
        self.unet.check_resolution(cfg.resolution, cfg.resolution)
        self.light = nn.Linear(cfg.g_channels[-1], cfg.light_dim)

    def time_embedding(self, t: torch.Tensor) -> torch.Tensor:
        """t: (B,) integer timesteps -> (B, time_dim), the embedding g conditions on (and s reuses)."""
        return self.time_mlp(t)

    def forward(self, x_t: torch.Tensor, image: torch.Tensor, t: torch.Tensor):
        """x_t: (B, 14, H, W), image: (B, 3, H, W), t: (B,) ->
        features (B, feature_dim, H, W), light (B, light_dim), t_emb (B, time_dim)."""
        t_emb = self.time_embedding(t)
        features, bottleneck = self.unet(torch.cat([x_t, image], dim=1), t_emb)
        light = self.light(bottleneck.mean(dim=(2, 3)))
        return features, light, t_emb


class GeneratorNet(nn.Module):
    """h^(t)(g features): the generated estimate x0_bar of the observation set (Sec. 3.3), in [-1, 1]."""

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.time_mlp = TimeMLP(cfg.time_dim)
        self.unet = UNet(cfg.feature_dim, X0_CHANNELS, cfg.h_channels, cfg.time_dim, "h_channels")
        self.unet.check_resolution(cfg.resolution, cfg.resolution)

    def forward(self, features: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """features: (B, feature_dim, H, W), t: (B,) -> x0_bar (B, 14, H, W) in [-1, 1]."""
        out, _ = self.unet(features, self.time_mlp(t))
        return torch.tanh(out)
