"""PNG previews for people: one contact sheet per example (not part of the data format).

A sheet is a grid of tiles, one per map. A tile is a label band (the map's name) above the
image; images narrower than ``MIN_TILE`` pixels are enlarged by an integer factor with nearest
neighbour, so a 64-pixel example still gives 256-pixel tiles and every source pixel stays a
square of equal pixels. Labels are drawn into their own band image and pasted, so text never
reaches an image or a neighbouring tile; a label too long for its band is shrunk, then cut
with an ellipsis. ``dataprep preview`` (dataprep/checks/shard_preview.py) uses the same tiles and labels.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from dataprep.format.colour import linear_to_srgb

MIN_TILE = 256              # pixels: a tile (= enlarged image) is at least this wide
BACKGROUND = (40, 40, 40)
TEXT = (230, 230, 230)
ELLIPSIS = "\u2026"


def to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


def tile_scale(width: int) -> int:
    """The integer enlargement that makes an image ``width`` pixels wide at least MIN_TILE wide."""
    return max(1, -(-MIN_TILE // max(1, width)))


def label_band(tile_width: int) -> int:
    """Pixel height of the label band of a tile ``tile_width`` wide (16 at 256, 32 at 512)."""
    return max(16, tile_width // 16)


def enlarge(pixels: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour enlargement by an integer factor: each pixel becomes a scale x scale square."""
    return np.repeat(np.repeat(pixels, scale, axis=0), scale, axis=1) if scale > 1 else pixels


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):   # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def label_image(text: str, width: int, height: int) -> tuple[Image.Image, str]:
    """A ``width`` x ``height`` band with ``text`` left-aligned and centred vertically, and the text
    actually drawn: the font is sized to the band, shrunk (to 60%, at least 8 px) to fit the width,
    and the text is then cut with an ellipsis if it still does not fit."""
    band = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(band)
    pad = max(2, height // 8)
    room_w, room_h = width - 2 * pad, height - 2 * pad

    def size_of(s: str, font) -> tuple[int, int, tuple]:
        box = draw.textbbox((0, 0), s, font=font)
        return box[2] - box[0], box[3] - box[1], box

    size = max(8, int(height * 0.7))
    smallest = max(8, int(size * 0.6))   # below this a long label is cut rather than shrunk further
    font = _font(size)
    while size > smallest and (size_of(text, font)[0] > room_w or size_of("Ag", font)[1] > room_h):
        size -= 1
        font = _font(size)
    shown = text
    if size_of(text, font)[0] > room_w:
        shown = ""
        for cut in range(len(text) - 1, -1, -1):
            if size_of(text[:cut].rstrip() + ELLIPSIS, font)[0] <= room_w:
                shown = text[:cut].rstrip() + ELLIPSIS
                break
    if shown:
        _, h, box = size_of("Ag", font)   # one reference height, so labels of a row share a baseline
        left = draw.textbbox((0, 0), shown, font=font)[0]
        draw.text((pad - left, (height - h) // 2 - box[1]), shown, fill=TEXT, font=font)
    return band, shown


def panels(layers: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    """(title, float RGB in [0, 1]) for each map: sRGB-encoded colours, normals as n/2 + 1/2,
    depth min-max normalised over the masked pixels (near = bright)."""
    mask = layers["mask"][..., 0] > 0
    rgb = layers["rgb"][..., :3]
    out = [("rgb (sRGB, exposure 1)", linear_to_srgb(rgb))]
    for side in ("front", "back"):
        out.append((f"albedo {side}", linear_to_srgb(layers[f"albedo_{side}"])))
    for side in ("front", "back"):
        out.append((f"normal {side}", np.where(mask[..., None], layers[f"normal_{side}"] * 0.5 + 0.5, 0)))
    depths = [layers[f"depth_{side}"][..., 0] for side in ("front", "back")]
    valid = np.concatenate([d[mask] for d in depths]) if mask.any() else np.array([0.0, 1.0])
    lo, hi = float(valid.min()), float(valid.max())
    for side, depth in zip(("front", "back"), depths):
        shade = np.where(mask, 1 - (depth - lo) / max(hi - lo, 1e-9) * 0.8, 0)
        out.append((f"depth {side}", np.repeat(shade[..., None], 3, axis=2)))
    out.append(("mask", np.repeat(mask[..., None].astype(float), 3, axis=2)))
    return out


def contact_sheet_size(height: int, width: int, tiles: int = 8, columns: int = 3) -> tuple[int, int]:
    """(width, height) in pixels of the sheet of ``tiles`` maps of ``height`` x ``width`` images."""
    scale = tile_scale(width)
    rows = -(-tiles // columns)
    return columns * width * scale, rows * (label_band(width * scale) + height * scale)


def write_contact_sheet(path: Path, layers: dict[str, np.ndarray], columns: int = 3) -> None:
    """The maps of one example (:func:`panels`) as tiles, ``columns`` to a row, in panel order."""
    items = panels(layers)
    h, w = items[0][1].shape[:2]
    scale = tile_scale(w)
    tile_w, band = w * scale, label_band(w * scale)
    sheet = Image.new("RGB", contact_sheet_size(h, w, len(items), columns), BACKGROUND)
    for k, (title, image) in enumerate(items):
        x, y = (k % columns) * tile_w, (k // columns) * (band + h * scale)
        sheet.paste(label_image(title, tile_w, band)[0], (x, y))
        sheet.paste(Image.fromarray(enlarge(to_uint8(image), scale)), (x, y + band))
    sheet.save(path)
