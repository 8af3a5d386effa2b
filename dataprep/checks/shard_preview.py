"""A contact sheet of the first examples of a shard or dataset, for people (not data).

One row per example, columns RGB, albedo front/back, normal front/back, depth front/back
(the per-map images of :func:`dataprep.format.preview.panels`), the example key in a band above each
row and the column titles in a band at the top. Small images are enlarged by an integer factor
(nearest neighbour, so pixels stay pixels) until a panel is at least ``preview.MIN_TILE`` pixels
wide; bands and labels are those of the per-example sheets (dataprep/format/preview.py).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from dataprep.format.preview import BACKGROUND, enlarge, label_band, label_image, panels, tile_scale, to_uint8
from dataprep.format.shards import read_shard

COLUMNS = ("rgb", "albedo front", "albedo back", "normal front", "normal back", "depth front", "depth back")
TITLES = ("rgb", "albedo F", "albedo B", "normal F", "normal B", "depth F", "depth B")


def sheet_size(rows: int, height: int, width: int) -> tuple[int, int]:
    """(width, height) in pixels of a sheet of ``rows`` examples of ``height`` x ``width`` images:
    a title band, then per row a key band and the enlarged images (bands: preview.label_band)."""
    scale = tile_scale(width)
    band = label_band(width * scale)
    return len(COLUMNS) * width * scale, band + rows * (band + height * scale)


def shard_paths(source: Path) -> list[Path]:
    """A shard file itself, or a dataset folder's visible ``*.tar`` in name order."""
    source = Path(source)
    if source.is_dir():
        paths = sorted(p for p in source.glob("*.tar") if not p.name.startswith("."))
        if not paths:
            raise ValueError(f"{source}: no .tar shards in this folder")
        return paths
    if not source.is_file():
        raise ValueError(f"{source}: no such shard or dataset folder")
    return [source]


def _row(layers: dict[str, np.ndarray]) -> list[np.ndarray]:
    by_title = {}
    for title, image in panels(layers):
        for column in COLUMNS:
            if title.startswith(column):
                by_title[column] = image
    return [by_title[column] for column in COLUMNS]


def write_dataset_preview(source: Path, out_png: Path, max_examples: int = 4) -> list[str]:
    """Write the contact sheet of the first ``max_examples`` examples of ``source`` (a shard .tar
    or a dataset folder, shards in name order) to ``out_png``; returns the keys shown.

    Reads only as far as it needs. Raises ShardError/ExrError on a shard that does not decode
    (run ``verify_dataset`` to find out what is wrong) and ValueError when there is nothing to show."""
    if max_examples < 1:
        raise ValueError(f"max_examples must be at least 1, not {max_examples}")
    rows: list[tuple[str, list[np.ndarray]]] = []
    for path in shard_paths(source):
        for example in read_shard(path):
            rows.append((example.key, _row(example.layers)))
            if len(rows) == max_examples:
                break
        if len(rows) == max_examples:
            break
    if not rows:
        raise ValueError(f"{source}: no examples to preview")
    h, w = rows[0][1][0].shape[:2]
    scale = tile_scale(w)
    pw, band = w * scale, label_band(w * scale)
    sheet = Image.new("RGB", sheet_size(len(rows), h, w), BACKGROUND)
    for c, title in enumerate(TITLES):
        sheet.paste(label_image(title, pw, band)[0], (c * pw, 0))
    for r, (key, images) in enumerate(rows):
        y = band + r * (band + h * scale)
        sheet.paste(label_image(key, len(COLUMNS) * pw, band)[0], (0, y))
        for c, image in enumerate(images):
            if image.shape[:2] != (h, w):
                raise ValueError(f"{key}: images are {image.shape[1]}x{image.shape[0]}, the first row's are {w}x{h}")
            sheet.paste(Image.fromarray(enlarge(to_uint8(image), scale)), (c * pw, y + band))
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out_png)
    return [key for key, _ in rows]
