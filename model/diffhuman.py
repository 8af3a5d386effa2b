"""DiffHuman: the four networks of the paper and the two ways to denoise an observation set.

    generate:  x0_bar = h(g(x_t, I, t))                                  (paper eq. 6)
    render:    x0_hat = render(S(x_t, I), pi), S = {p : f(p; g(x_t, I, t)) = 0}   (paper eq. 4)
    shade:     C = A^F ⊙ s(N^F, l(I), t)                                  (paper eq. 5)

All tensors are channels-first images (B, C, H, W) in the normalised units of model.normalise;
3D points are in the camera frame in metres. ``render_pixels`` traces front and back surfaces
along the same pixel rays (the data's inverted z-buffer), differentiably (IDR).
"""
from __future__ import annotations

import torch
from torch import nn

from .config import Config
from .fields import ConditionedField, SDFField, ShadingNet
from .normalise import ALBEDO, DEPTHS, NORMALS, SCENE_HALF_EXTENT_M, X0_CHANNELS, observed_channels, srgb_encode, x0_half_range
from .tracing import implicit_points, trace_front_and_back
from .unet import FeatureNet, GeneratorNet


class DiffHuman(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.g = FeatureNet(cfg.network)
        self.h = GeneratorNet(cfg.network)
        self.f = SDFField(cfg.network)
        self.s = ShadingNet(cfg.network)
        obs = cfg.observations
        # Not parameters and not saved: both follow from the config the checkpoint stores.
        self.register_buffer("observed", torch.from_numpy(observed_channels(obs)), persistent=False)
        half = torch.from_numpy(x0_half_range(obs.depth_scale_m)) * self.observed
        self.register_buffer("x0_half_range", half.view(1, -1, 1, 1), persistent=False)

    # -- the paper's building blocks -------------------------------------------------------
    def features(self, x_t, image, t):
        """g: (features (B, F, H, W), light code (B, L), timestep embedding (B, T))."""
        return self.g(x_t, image, t)

    def generate(self, features, t):
        """h: x0_bar (B, 14, H, W), each channel in [-x0_half_range, x0_half_range] (h's tanh scaled:
        depth spans the scene volume); channels outside the observation set are BACKGROUND (0)."""
        return self.h(features, t) * self.x0_half_range

    def field(self, features, K, z_ref) -> ConditionedField:
        """f conditioned on one batch of pixel-aligned features and cameras."""
        return ConditionedField(self.f, features, K, z_ref)

    def shade(self, albedo01, normals, light, t_emb):
        """C = A ⊙ s(N, l, t); albedo01 and normals channels-last (B, ..., 3)."""
        return albedo01 * self.s(normals, light, t_emb)

    def shade_srgb(self, albedo01, normals, light, t_emb):
        """The shaded colour as the conditioning image encodes it: sRGB of clip(C, 0, 1), in [0, 1].
        C is linear light (paper eq. 5); the image I is the sRGB encoding of the linear radiance
        (model.normalise.tone_map), so the losses and metrics compare C in I's encoding."""
        return srgb_encode(self.shade(albedo01, normals, light, t_emb).clamp(0.0, 1.0))

    # -- render: sphere tracing the implicit surface ----------------------------------------
    def render_pixels(self, field: ConditionedField, K, z_ref, uv):
        """Trace front and back surfaces through pixel coordinates uv (B, R, 2).

        Returns x0_hat values (B, R, 14) in normalised units (all 14 channels, whatever the
        observation set), hit masks (B, R) for front and back,
        and the differentiable front albedo and normals used for shading. Rays run in fp32 (the
        paper's f and tracing never use reduced precision).
        """
        rc = self.cfg.render
        with torch.autocast(device_type=uv.device.type, enabled=False):
            z_near = z_ref - SCENE_HALF_EXTENT_M
            z_far = z_ref + SCENE_HALF_EXTENT_M
            sdf = lambda p: field(p)[0]  # noqa: E731 - tracing needs only the distance
            traced = trace_front_and_back(sdf, K, uv, z_near, z_far, rc.trace_steps, rc.trace_epsilon)
            origin = torch.zeros_like(traced.directions)
            out = []
            # Both hits are parameterised by the distance from the camera centre along the same
            # pixel ray (the back trace ran toward the camera from the far side).
            for t in (traced.t_front, traced.t_back):
                points = implicit_points(sdf, origin, traced.directions, t, rc.grad_clamp)
                _, albedo, grad = field.sdf_and_gradient(points)
                out.append((points, albedo, torch.nn.functional.normalize(grad, dim=-1)))
            hit_front = traced.hit_front
            hit_back = traced.hit_back & hit_front  # background in every map where the front misses
            values = torch.zeros(*uv.shape[:2], X0_CHANNELS, device=uv.device, dtype=traced.directions.dtype)
            for side, (points, albedo, normals) in enumerate(out):
                values[..., ALBEDO[side]] = 2 * albedo - 1
                values[..., NORMALS[side]] = normals
                depth_scale = self.cfg.observations.depth_scale_m
                values[..., DEPTHS[side]] = ((points[..., 2] - z_ref[:, None]) / depth_scale)[..., None]
        return values, hit_front, hit_back, out[0][1], out[0][2]
