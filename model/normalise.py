"""The one documented, invertible map between stored examples and the model's [-1, 1] tensors.

docs/model.md quotes this. Per channel of the observation set x0 (dataprep.format.schema order
A^F, A^B, N^F, N^B, D^F, D^B):

- albedo a in [0, 1]          -> 2 a - 1
- normals n in [-1, 1]        -> n (unchanged; unit camera-frame vectors, OpenCV axes)
- depth z (metres, camera z)  -> (z - z_ref) / depth_scale_m, clipped to +-SCENE_HALF_EXTENT_M / depth_scale_m

where z_ref is the camera-frame depth of the scan's centre (the origin of the canonical frame,
which dataprep centres on the bounding box), so depth is relative to where the person stands.
``depth_scale_m`` is the config's ``observations.depth_scale_m`` (0.25 m by default: a person's
front and back surfaces lie within about +-0.2 m of z_ref, so a person's shape spans most of
[-1, 1] and an 11 cm backpack is 0.44 units; the first wave used 1 m, where it was 0.11 and its
squared error ~100x smaller than a colour flip). Depth is clipped only at the edge of the scene
volume, SCENE_HALF_EXTENT_M either side of z_ref (+-4 units at 0.25 m), so an outstretched arm
keeps its depth; ``x0_half_range`` gives the per-channel bound the generator and the sampler use.

SCENE_HALF_EXTENT_M is a separate fact: the half-size of the volume the implicit field lives in
(f's coordinates are (p - [0, 0, z_ref]) / SCENE_HALF_EXTENT_M), the rays are traced through and
the mesh is extracted from. It does not change with the depth normalisation.
Background pixels (mask 0) hold BACKGROUND in every channel of x0 and are never noised
(model.diffusion): the model works on the foreground only.

Conditioning image I: the linear HDR radiance (premultiplied, background 0) is tone mapped by
``tone_map``: sRGB encoding of clip(radiance * exposure, 0, 1) with exposure 1 (dataprep's HDRI
normalisation puts a white diffuse object near radiance 1), then mapped to [-1, 1]. A real sRGB
photo is therefore fed as 2 * pixel / 255 - 1 after masking: the same function without the
encoding step.
"""
from __future__ import annotations

import numpy as np
import torch

from dataprep.format.schema import OBSERVATION_CHANNELS, OBSERVATION_LAYERS

SCENE_HALF_EXTENT_M = 1.0     # metres either side of the scan centre: the field's unit, the tracing and mesh volume
BACKGROUND = 0.0              # x0 value outside the mask, in normalised units
X0_CHANNELS = OBSERVATION_CHANNELS   # x0's channel count (14), from the schema
# Channel slices of x0, from the schema (3+3+3+3+1+1).
_offsets = np.cumsum([0] + [len(layer.channels) for layer in OBSERVATION_LAYERS])
SLICES = {layer.name: slice(int(a), int(b)) for layer, a, b in zip(OBSERVATION_LAYERS, _offsets[:-1], _offsets[1:])}
ALBEDO = (SLICES["albedo_front"], SLICES["albedo_back"])
NORMALS = (SLICES["normal_front"], SLICES["normal_back"])
DEPTHS = (SLICES["depth_front"], SLICES["depth_back"])


def reference_depth(cam_to_world: np.ndarray) -> float:
    """Camera-frame z of the world origin (the scan centre) for an OpenCV cam_to_world."""
    rotation, centre = np.asarray(cam_to_world)[:3, :3], np.asarray(cam_to_world)[:3, 3]
    return float((-centre) @ rotation[:, 2])


def x0_half_range(depth_scale_m: float) -> np.ndarray:
    """Per channel of x0 (14,), the largest |value|: 1 for albedo and normals, the scene volume
    in depth units (SCENE_HALF_EXTENT_M / depth_scale_m) for depth. x0 lies in [-r, r]."""
    half = np.ones(X0_CHANNELS, np.float32)
    for s in DEPTHS:
        half[s] = SCENE_HALF_EXTENT_M / depth_scale_m
    return half


def _per_channel(z_ref: float, depth_scale_m: float) -> tuple[np.ndarray, np.ndarray]:
    """normalise_x0's map as one affine per channel: x -> x * scale + offset (then clipped)."""
    scale, offset = np.ones(X0_CHANNELS, np.float32), np.zeros(X0_CHANNELS, np.float32)
    for s in ALBEDO:
        scale[s], offset[s] = 2.0, -1.0
    for s in DEPTHS:
        scale[s], offset[s] = 1.0 / depth_scale_m, -z_ref / depth_scale_m
    return scale, offset


def normalise_x0(x0, mask, z_ref: float, depth_scale_m: float, channel_axis: int = -1):
    """Stored values -> normalised units, background = BACKGROUND; numpy (H, W, 14) by default, or
    a torch tensor, channels along ``channel_axis`` (the loader: (14, H, W), axis 0). ``mask`` has
    the shape of x0 without the channel axis.

    One affine per channel (``_per_channel``): 2 a - 1, n, (z - z_ref) / depth_scale_m, then
    clipped to +-x0_half_range. Both layouts compute the same float32 products, so they agree bit
    for bit.
    """
    scale, offset = _per_channel(z_ref, depth_scale_m)
    half = x0_half_range(depth_scale_m)
    shape = [1] * np.ndim(x0)
    shape[channel_axis] = X0_CHANNELS
    if isinstance(x0, torch.Tensor):
        scale, offset = torch.from_numpy(scale).view(shape), torch.from_numpy(offset).view(shape)
        half = torch.from_numpy(half).view(shape)
        out = torch.minimum(torch.maximum(torch.addcmul(offset, x0.float(), scale), -half), half)
        background = ~(torch.as_tensor(mask) > 0).unsqueeze(channel_axis)
        return out.masked_fill_(background, BACKGROUND)
    x = np.asarray(x0, np.float32) * scale.reshape(shape) + offset.reshape(shape)
    out = np.clip(x, -half.reshape(shape), half.reshape(shape))
    out[np.broadcast_to(~np.expand_dims(np.asarray(mask) > 0, channel_axis), out.shape)] = BACKGROUND
    return out


def denormalise_x0(x: torch.Tensor | np.ndarray, z_ref, depth_scale_m: float) -> torch.Tensor | np.ndarray:
    """Inverse of normalise_x0 on the foreground, channels last (..., 14); z_ref broadcasts."""
    out = x.clone() if isinstance(x, torch.Tensor) else np.array(x, dtype=np.float32, copy=True)
    for s in ALBEDO:
        out[..., s] = (out[..., s] + 1.0) / 2.0
    for s in DEPTHS:
        out[..., s] = out[..., s] * depth_scale_m + z_ref
    return out


TYPES = {"albedo": ALBEDO, "normal": NORMALS, "depth": DEPTHS}   # observation type -> (front, back) slices


def observed_channels(obs) -> np.ndarray:
    """Which of x0's 14 channels the model diffuses, (14,) bool, from a config's ``observations``
    (its ``albedo``/``normals``/``depth``/``back`` switches: the paper's observation-set ablation).
    The others hold BACKGROUND in x0, x_t and every prediction, like the background pixels."""
    keep = np.zeros(X0_CHANNELS, bool)
    for name, on in (("albedo", obs.albedo), ("normal", obs.normals), ("depth", obs.depth)):
        if on:
            for side, s in enumerate(TYPES[name]):
                keep[s] = side == 0 or obs.back
    return keep


def srgb_encode(linear):
    """The sRGB transfer function on values in [0, 1] (IEC 61966-2-1), numpy or torch (differentiable:
    the power branch never sees values below the toe, so its gradient is finite everywhere)."""
    xp = torch if isinstance(linear, torch.Tensor) else np
    toe = 0.0031308
    power = 1.055 * xp.maximum(linear, xp.full_like(linear, toe)) ** (1 / 2.4) - 0.055
    return xp.where(linear <= toe, linear * 12.92, power)


def tone_map(radiance, exposure: float = 1.0):
    """Linear HDR RGB -> conditioning image in [-1, 1] (sRGB-encoded, clipped), float32; numpy or
    torch, any layout (element-wise). Computed in float64 so that both give the same float32 bits."""
    is_torch = isinstance(radiance, torch.Tensor)
    c = ((radiance.double() if is_torch else np.asarray(radiance, np.float64)) * exposure).clip(0.0, 1.0)
    out = 2.0 * srgb_encode(c) - 1.0
    return out.float() if is_torch else out.astype(np.float32)


def photo_to_condition(rgb8: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A real sRGB photo (H, W, 3) uint8 and its mask -> the conditioning image in [-1, 1]."""
    image = np.asarray(rgb8, np.float32) / 255.0 * (np.asarray(mask)[..., None] > 0)
    return 2.0 * image - 1.0
