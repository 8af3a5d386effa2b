"""sRGB transfer functions (IEC 61966-2-1). The one place that decodes 8-bit textures."""
import numpy as np


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear values in [0, 1] (piecewise, not gamma 2.2)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear values -> sRGB-encoded values; input is clipped to [0, 1] first."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


def decode_8bit_srgb(pixels: np.ndarray) -> np.ndarray:
    """uint8 sRGB image -> float32 linear albedo in [0, 1]."""
    return srgb_to_linear(np.asarray(pixels, dtype=np.float64) / 255.0).astype(np.float32)
