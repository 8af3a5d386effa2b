"""PNG previews for people: one contact sheet per example (not part of the data format)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from .colour import linear_to_srgb


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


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


def write_contact_sheet(path: Path, layers: dict[str, np.ndarray], columns: int = 3) -> None:
    items = panels(layers)
    h, w = items[0][1].shape[:2]
    label = 14
    rows = (len(items) + columns - 1) // columns
    sheet = Image.new("RGB", (columns * w, rows * (h + label)), (40, 40, 40))
    draw = ImageDraw.Draw(sheet)
    for k, (title, image) in enumerate(items):
        x, y = (k % columns) * w, (k // columns) * (h + label)
        sheet.paste(Image.fromarray(_to_uint8(image)), (x, y + label))
        draw.text((x + 2, y + 1), title, fill=(230, 230, 230))
    sheet.save(path)
