"""The one documented, invertible map between stored examples and the model's [-1, 1] tensors.

docs/model.md quotes this. Per channel of the observation set x0 (dataprep.schema order
A^F, A^B, N^F, N^B, D^F, D^B):

- albedo a in [0, 1]          -> 2 a - 1
- normals n in [-1, 1]        -> n (unchanged; unit camera-frame vectors, OpenCV axes)
- depth z (metres, camera z)  -> (z - z_ref) / DEPTH_HALF_RANGE_M, clipped to [-1, 1]

where z_ref is the camera-frame depth of the scan's centre (the origin of the canonical frame,
which dataprep centres on the bounding box), so depth is relative to where the person stands.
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

from dataprep.schema import OBSERVATION_LAYERS

DEPTH_HALF_RANGE_M = 1.0      # metres of depth either side of z_ref that map to [-1, 1]
BACKGROUND = 0.0              # x0 value outside the mask, in normalised units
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


def _per_channel(z_ref: float) -> tuple[np.ndarray, np.ndarray]:
    """normalise_x0's map as one affine per channel: x -> x * scale + offset (then clipped)."""
    scale, offset = np.ones(14, np.float32), np.zeros(14, np.float32)
    for s in ALBEDO:
        scale[s], offset[s] = 2.0, -1.0
    for s in DEPTHS:
        scale[s], offset[s] = 1.0 / DEPTH_HALF_RANGE_M, -z_ref / DEPTH_HALF_RANGE_M
    return scale, offset


def normalise_x0(x0, mask, z_ref: float, channel_axis: int = -1):
    """Stored values -> [-1, 1], background = BACKGROUND; numpy (H, W, 14) by default, or a torch
    tensor, channels along ``channel_axis`` (the loader: (14, H, W), axis 0). ``mask`` has the
    shape of x0 without the channel axis.

    One affine per channel (``_per_channel``): 2 a - 1, n, (z - z_ref) / DEPTH_HALF_RANGE_M, then
    clipped. With a half range of 1 m every product is exact, so both layouts give identical values.
    """
    scale, offset = _per_channel(z_ref)
    shape = [1] * np.ndim(x0)
    shape[channel_axis] = 14
    if isinstance(x0, torch.Tensor):
        scale, offset = torch.from_numpy(scale).view(shape), torch.from_numpy(offset).view(shape)
        out = torch.addcmul(offset, x0.float(), scale).clamp_(-1.0, 1.0)
        background = ~(torch.as_tensor(mask) > 0).unsqueeze(channel_axis)
        return out.masked_fill_(background, BACKGROUND)
    out = np.clip(np.asarray(x0, np.float32) * scale.reshape(shape) + offset.reshape(shape), -1.0, 1.0)
    out[np.broadcast_to(~np.expand_dims(np.asarray(mask) > 0, channel_axis), out.shape)] = BACKGROUND
    return out


def denormalise_x0(x: torch.Tensor | np.ndarray, z_ref) -> torch.Tensor | np.ndarray:
    """Inverse of normalise_x0 on the foreground, channels last (..., 14); z_ref broadcasts."""
    out = x.clone() if isinstance(x, torch.Tensor) else np.array(x, dtype=np.float32, copy=True)
    for s in ALBEDO:
        out[..., s] = (out[..., s] + 1.0) / 2.0
    for s in DEPTHS:
        out[..., s] = out[..., s] * DEPTH_HALF_RANGE_M + z_ref
    return out


def depth_to_normalised(z, z_ref):
    return (z - z_ref) / DEPTH_HALF_RANGE_M


def tone_map(radiance, exposure: float = 1.0):
    """Linear HDR RGB -> conditioning image in [-1, 1] (sRGB-encoded, clipped), float32; numpy or
    torch, any layout (element-wise). Computed in float64 so that both give the same float32 bits."""
    is_torch = isinstance(radiance, torch.Tensor)
    xp = torch if is_torch else np
    c = ((radiance.double() if is_torch else np.asarray(radiance, np.float64)) * exposure).clip(0.0, 1.0)
    out = 2.0 * xp.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055) - 1.0
    return out.float() if is_torch else out.astype(np.float32)


def photo_to_condition(rgb8: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A real sRGB photo (H, W, 3) uint8 and its mask -> the conditioning image in [-1, 1]."""
    image = np.asarray(rgb8, np.float32) / 255.0 * (np.asarray(mask)[..., None] > 0)
    return 2.0 * image - 1.0
