"""sRGB transfer functions (IEC 61966-2-1). The one place that decodes 8-bit textures.

Integer images decode through a table: every code value is decoded once by the float64
`srgb_to_linear` and cast to float32, so the result is bit-identical to decoding each pixel in
float64, without full-image float64 temporaries (an 8192^2 RGB texture was 1.6 GB of float64 per
temporary; through the table it costs its float32 output and nothing else).
"""
from functools import lru_cache

import numpy as np

# Pixels decoded per step where an image is decoded in row chunks: a bounded temporary (~30 MB
# at most, as float64 RGB and its companions) whatever the image's size.
CHUNK_PIXELS = 1 << 19


def rows_per_chunk(width: int) -> int:
    """Rows of a `width`-pixel-wide image that make one chunk of about CHUNK_PIXELS."""
    return max(1, CHUNK_PIXELS // max(1, width))


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear values in [0, 1] (piecewise, not gamma 2.2)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear values -> sRGB-encoded values; input is clipped to [0, 1] first."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


@lru_cache(maxsize=2)
def srgb_table(bits: int) -> np.ndarray:
    """float32 linear value of every `bits`-bit sRGB code (256 or 65536 entries), read-only."""
    codes = np.arange(2 ** bits, dtype=np.float64)
    table = srgb_to_linear(codes / float(2 ** bits - 1)).astype(np.float32)
    table.flags.writeable = False
    return table


def decode_srgb(codes: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """uint8 or uint16 sRGB codes -> float32 linear values of the same shape (into `out` if given)."""
    codes = np.asarray(codes)
    if codes.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"sRGB codes must be uint8 or uint16, got {codes.dtype}")
    return np.take(srgb_table(8 * codes.dtype.itemsize), codes, out=out)


def decode_8bit_srgb(pixels: np.ndarray) -> np.ndarray:
    """uint8 sRGB image -> float32 linear albedo in [0, 1]."""
    return decode_srgb(np.asarray(pixels, dtype=np.uint8))
