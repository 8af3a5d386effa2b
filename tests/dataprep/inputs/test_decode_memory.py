"""Decoding stays within ~2x the decoded float32 size (issue 23, item 3), measured at CI size in
a fresh process (peak RSS above the same process's imports), and the table decode is
bit-identical to decoding every pixel in float64."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
from PIL import Image

from dataprep.format.colour import decode_srgb, srgb_table, srgb_to_linear

ROOT = Path(__file__).resolve().parents[3]

MEASURE = """
import json, resource, sys
from pathlib import Path
import dataprep.inputs.scans, dataprep.inputs.hdri, numpy
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
kind, path = sys.argv[1], Path(sys.argv[2])
if kind == "texture":
    result, _ = dataprep.inputs.scans.read_texture(path)
    decoded = result.nbytes
elif kind == "hdri":
    result = dataprep.inputs.hdri.load_environment(path)
    decoded = result.radiance.nbytes
else:
    dataprep.inputs.hdri.check_environment(path)
    decoded = 12 * 4096 * 2048
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"above_imports": peak - before, "decoded": decoded}))
"""


def _measure(kind: str, path: Path) -> float:
    """Peak RSS gained by the decode in a fresh interpreter, over the float32 size decoded."""
    out = subprocess.run([sys.executable, "-c", MEASURE, kind, str(path)], capture_output=True, text=True,
                         check=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return result["above_imports"] / result["decoded"]


def test_the_tables_match_the_float64_decode_bit_for_bit():
    for bits in (8, 16):
        codes = np.arange(2 ** bits)
        expected = srgb_to_linear(codes / float(2 ** bits - 1)).astype(np.float32)
        assert np.array_equal(srgb_table(bits).view(np.uint32), expected.view(np.uint32))
    image = np.random.default_rng(0).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    expected = srgb_to_linear(image.astype(np.float64) / 255.0).astype(np.float32)
    assert np.array_equal(decode_srgb(image).view(np.uint32), expected.view(np.uint32))


def test_a_texture_decodes_within_twice_its_float32_size(tmp_path):
    # 3072^2 RGB: 113 MB as float32, 38 MB as Pillow decodes it; the old float64 decode took 9x.
    pixels = np.random.default_rng(1).integers(0, 256, (3072, 1, 3), dtype=np.uint8)
    Image.fromarray(np.repeat(pixels, 3072, axis=1)).save(tmp_path / "big.png", compress_level=1)
    ratio = _measure("texture", tmp_path / "big.png")
    assert ratio < 2.0, f"read_texture peaked at {ratio:.2f}x the decoded float32 size"


def test_an_hdri_loads_within_twice_and_is_checked_in_a_fraction_of_its_float32_size(tmp_path):
    # 4096x2048: 100 MB as float32; the old load took 3.6x, its check (the same load) too.
    rows = np.linspace(2.0, 0.1, 2048, dtype=np.float32)[:, None, None]
    rgb = np.ascontiguousarray(np.broadcast_to(rows, (2048, 4096, 3)))
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"RGB": rgb}) as f:
        f.write(str(tmp_path / "sky.exr"))
    load = _measure("hdri", tmp_path / "sky.exr")
    check = _measure("check", tmp_path / "sky.exr")
    assert load < 2.0, f"load_environment peaked at {load:.2f}x the decoded float32 size"
    assert check < 0.6, f"check_environment peaked at {check:.2f}x the decoded float32 size"
