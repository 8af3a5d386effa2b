"""The one place that names the channels of an example, shared by writer and reader.

Imports numpy only (never mitsuba): ``model/`` reads shards through this module.
See docs/format.md for the prose version; every statement there is derived from this table.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCHEMA_VERSION = "1.0"


@dataclass(frozen=True)
class Layer:
    """One EXR layer: ``name.channel`` for each channel, all at the image resolution."""

    name: str
    channels: tuple[str, ...]
    pixel_type: str          # "half" or "float" (EXR pixel types)
    meaning: str
    value_range: tuple[float, float]
    background: float        # value stored where the mask is 0

    @property
    def exr_names(self) -> tuple[str, ...]:
        return tuple(f"{self.name}.{c}" for c in self.channels)

    @property
    def dtype(self):
        return np.float16 if self.pixel_type == "half" else np.float32


# Lowercase x/y/z (and r/g/b for albedo, v for scalars) on data layers, because DWA-style
# codecs treat R, G, B and Y suffixes as perceptual colour and quantise them; only the shaded
# image, which is a picture, uses the conventional R, G, B, A names that viewers recognise.
RGB = Layer("rgb", ("R", "G", "B", "A"), "half",
            "shaded linear HDR radiance under the HDRI, premultiplied by A; A = fraction of the "
            "pixel's area covered by the scan (box filter over all samples)", (0.0, np.inf), 0.0)
MASK = Layer("mask", ("v",), "half",
             "1 where the ray through the pixel centre hits the scan, else 0", (0.0, 1.0), 0.0)
ALBEDO_FRONT = Layer("albedo_front", ("r", "g", "b"), "half",
                     "linear diffuse albedo at the nearest hit", (0.0, 1.0), 0.0)
ALBEDO_BACK = Layer("albedo_back", ("r", "g", "b"), "half",
                    "linear diffuse albedo at the farthest hit", (0.0, 1.0), 0.0)
NORMAL_FRONT = Layer("normal_front", ("x", "y", "z"), "half",
                     "unit outward shading normal at the nearest hit, camera frame", (-1.0, 1.0), 0.0)
NORMAL_BACK = Layer("normal_back", ("x", "y", "z"), "half",
                    "unit outward shading normal at the farthest hit, camera frame (not flipped)",
                    (-1.0, 1.0), 0.0)
DEPTH_FRONT = Layer("depth_front", ("z",), "float",
                    "camera-frame z (along the optical axis) of the nearest hit, scene units",
                    (0.0, np.inf), 0.0)
DEPTH_BACK = Layer("depth_back", ("z",), "float",
                   "camera-frame z (along the optical axis) of the farthest hit, scene units",
                   (0.0, np.inf), 0.0)

# The paper's observation set x0: A^F, A^B, N^F, N^B, D^F, D^B (3+3+3+3+1+1 = 14 channels).
OBSERVATION_LAYERS = (ALBEDO_FRONT, ALBEDO_BACK, NORMAL_FRONT, NORMAL_BACK, DEPTH_FRONT, DEPTH_BACK)
OBSERVATION_CHANNELS = sum(len(layer.channels) for layer in OBSERVATION_LAYERS)
LAYERS = (RGB, MASK) + OBSERVATION_LAYERS
# Written only when asked (`[render] keep_noisy = true` with `denoise = "oidn"`, docs/jobs.md).
RGB_NOISY = Layer("rgb_noisy", ("R", "G", "B", "A"), "half",
                  "the shaded RGB as path traced, before denoising (same A as rgb)", (0.0, np.inf), 0.0)
OPTIONAL_LAYERS = (RGB_NOISY,)
LAYERS_BY_NAME = {layer.name: layer for layer in LAYERS + OPTIONAL_LAYERS}

# EXR compressions we accept: lossless only (PXR24 is lossy for float32, B44/DWA always lossy).
LOSSLESS_COMPRESSIONS = ("none", "rle", "zips", "zip", "piz")
DEFAULT_COMPRESSION = "zip"


def observation_set(layers: dict[str, np.ndarray]) -> np.ndarray:
    """Stack decoded layers into the paper's (H, W, 14) float32 x0, in the paper's order."""
    return np.concatenate([np.asarray(layers[layer.name], np.float32).reshape(
        *layers[layer.name].shape[:2], len(layer.channels)) for layer in OBSERVATION_LAYERS], axis=-1)
