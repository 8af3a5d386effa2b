"""Contact sheets a person can read at any resolution: tiles at least MIN_TILE pixels wide,
images enlarged by exact nearest neighbour, labels kept inside their tile's band.

Each sheet is rebuilt here block by block (band, image, background) and compared pixel for
pixel, so a label pixel outside its band, or an image pixel that is not its source pixel
repeated, fails the test."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import coloured_scan, sphere
from PIL import Image

from dataprep.format.exr import decode_example, encode_example
from dataprep.format.preview import (BACKGROUND, ELLIPSIS, MIN_TILE, contact_sheet_size, label_band, label_image, panels,
                              tile_scale, to_uint8, write_contact_sheet)
from dataprep.checks.shard_preview import COLUMNS, TITLES, sheet_size, write_dataset_preview
from dataprep.format.shards import encode_npz, write_shard


def synthetic_layers(size: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Every schema layer of a size x size example: a disc of random colours, normals and depths."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size]
    mask = ((yy - size / 2) ** 2 + (xx - size / 2) ** 2 < (size / 3) ** 2).astype(np.float32)[..., None]
    normals = rng.normal(size=(2, size, size, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    depth = (3 + rng.random((size, size, 1))).astype(np.float32)
    return {"rgb": np.concatenate([rng.random((size, size, 3)).astype(np.float32) * mask, mask], -1),
            "mask": mask,
            "albedo_front": rng.random((size, size, 3)).astype(np.float32) * mask,
            "albedo_back": rng.random((size, size, 3)).astype(np.float32) * mask,
            "normal_front": normals[0] * mask, "normal_back": normals[1] * mask,
            "depth_front": depth * mask, "depth_back": (depth + 0.3) * mask}


def nearest(pixels: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour enlargement by index arithmetic (independent of dataprep.format.preview.enlarge)."""
    rows = np.arange(pixels.shape[0] * scale) // scale
    cols = np.arange(pixels.shape[1] * scale) // scale
    return pixels[rows][:, cols]


def text_columns(band: np.ndarray) -> np.ndarray:
    """Column indices of a band that hold a pixel other than the background."""
    return np.flatnonzero((band != np.array(BACKGROUND, np.uint8)).any(axis=(0, 2)))


@pytest.mark.parametrize("size", [32, 64, 512])
def test_contact_sheet_tiles_images_and_labels(size, tmp_path):
    layers = synthetic_layers(size)
    path = tmp_path / "sheet.png"
    write_contact_sheet(path, layers)
    sheet = np.asarray(Image.open(path).convert("RGB"))

    scale = tile_scale(size)
    tile_w, band = size * scale, label_band(size * scale)
    assert tile_w >= MIN_TILE and tile_w < MIN_TILE + size   # the smallest integer factor that reaches it
    assert (sheet.shape[1], sheet.shape[0]) == contact_sheet_size(size, size) == (3 * tile_w, 3 * (band + tile_w))

    expected = np.full_like(sheet, BACKGROUND)   # tile 8 of the 3 x 3 grid stays empty
    for k, (title, image) in enumerate(panels(layers)):
        x, y = (k % 3) * tile_w, (k // 3) * (band + tile_w)
        label, shown = label_image(title, tile_w, band)
        assert shown == title, "a map title is cut although the tile is at least 256 pixels wide"
        label = np.asarray(label)
        assert label.shape == (band, tile_w, 3) and len(text_columns(label)) > 0
        expected[y:y + band, x:x + tile_w] = label
        pixels = to_uint8(image)
        expected[y + band:y + band + tile_w, x:x + tile_w] = nearest(pixels, scale)
        # The enlarged image's every scale x scale block is one source pixel.
        assert np.array_equal(sheet[y + band:y + band + tile_w:scale, x:x + tile_w:scale], pixels)
    assert np.array_equal(sheet, expected)


@pytest.mark.parametrize("width, height", [(256, 16), (512, 32), (60, 16)])
def test_a_long_label_is_cut_with_an_ellipsis_inside_its_band(width, height):
    text = "a_scan_identifier_far_too_long_for_any_tile_of_this_sheet_" * 3 + "v000"
    band, shown = label_image(text, width, height)
    assert band.size == (width, height)
    assert shown.endswith(ELLIPSIS) and text.startswith(shown[:-1].rstrip())
    columns = text_columns(np.asarray(band))
    pad = max(2, height // 8)
    assert columns.min() >= pad - 1 and columns.max() < width - pad + 1, "text reaches the tile's edge"
    rows = np.flatnonzero((np.asarray(band) != np.array(BACKGROUND, np.uint8)).any(axis=(1, 2)))
    assert rows.min() >= 1 and rows.max() < height - 1, "text reaches the band's top or bottom edge"
    short, shown = label_image("mask", width, height)
    assert shown == "mask"


def _write_synthetic_shard(path, size: int, keys: list[str]) -> list[dict]:
    """A shard of synthetic examples; returns their layers as read back (EXR stores half floats)."""
    exrs = [encode_example(synthetic_layers(size, seed=k)) for k in range(len(keys))]
    write_shard(path, {key: {"exr": exr, "json": b"{}", "npz": encode_npz({})} for key, exr in zip(keys, exrs)})
    return [decode_example(exr) for exr in exrs]


@pytest.mark.parametrize("size", [32, 64, 512])
def test_dataset_preview_layout(size, tmp_path):
    """`dataprep preview`: a title band, then per example a key band and one row of 7 enlarged maps
    (docs/cli.md); the longest key a tar member name allows still fits its band uncut."""
    keys = ["person_v000", "x" * 90 + "_v001"]
    layers = _write_synthetic_shard(tmp_path / "shard-000000.tar", size, keys)
    out = tmp_path / "preview.png"
    assert write_dataset_preview(tmp_path, out) == keys
    sheet = np.asarray(Image.open(out).convert("RGB"))
    scale = tile_scale(size)
    pw, band = size * scale, label_band(size * scale)
    assert pw >= MIN_TILE
    assert (sheet.shape[1], sheet.shape[0]) == sheet_size(2, size, size) == (7 * pw, band + 2 * (band + size * scale))

    expected = np.empty_like(sheet)
    for c, title in enumerate(TITLES):
        expected[:band, c * pw:(c + 1) * pw] = np.asarray(label_image(title, pw, band)[0])
    by_title = [dict(panels(example)) for example in layers]
    for r, key in enumerate(keys):
        y = band + r * (band + size * scale)
        label, shown = label_image(key, 7 * pw, band)
        assert shown == key
        expected[y:y + band] = np.asarray(label)
        for c, column in enumerate(COLUMNS):
            image = next(v for t, v in by_title[r].items() if t.startswith(column))
            expected[y + band:y + band + size * scale, c * pw:(c + 1) * pw] = nearest(to_uint8(image), scale)
    assert np.array_equal(sheet, expected)


def test_view_writes_the_documented_sheet(tmp_path):
    """`dataprep view` (and `demo`'s loose views) write one 3 x 3 sheet per view."""
    from dataprep.render.views import ViewSettings, render_views

    scan = coloured_scan(sphere(0.5, subdivisions=3), (0.5, 0.3, 0.2), "ball")
    render_views(scan, None, tmp_path, [0.0], ViewSettings(resolution=32, spp=1))
    with Image.open(tmp_path / "ball_v000.png") as image:
        assert image.size == contact_sheet_size(32, 32) == (3 * 256, 3 * (16 + 256))
