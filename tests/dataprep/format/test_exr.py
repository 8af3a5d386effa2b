"""The EXR writer/reader and the schema: types, names, codecs, errors, and no mitsuba import."""
import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

from dataprep.format import schema
from dataprep.format.exr import ExrError, decode_example, encode_example, exr_threads, read_example, write_example


def _layers(h=6, w=5, seed=0):
    rng = np.random.default_rng(seed)
    return {layer.name: rng.uniform(0.1, 3.0, (h, w, len(layer.channels))) for layer in schema.LAYERS}


def test_round_trip_keeps_values_to_the_stored_precision():
    layers = _layers()
    decoded = decode_example(encode_example(layers))
    assert set(decoded) == {layer.name for layer in schema.LAYERS}
    for layer in schema.LAYERS:
        expected = layers[layer.name].astype(layer.dtype).astype(np.float32)
        np.testing.assert_array_equal(decoded[layer.name], expected)
    x0 = schema.observation_set(decoded)
    assert x0.shape == (6, 5, 14)
    np.testing.assert_array_equal(x0[..., 0:3], decoded["albedo_front"])
    np.testing.assert_array_equal(x0[..., 12], decoded["depth_front"][..., 0])
    np.testing.assert_array_equal(x0[..., 13], decoded["depth_back"][..., 0])


@pytest.mark.parametrize("compression", ["zip", "piz"])
def test_bytes_do_not_depend_on_the_number_of_encoding_threads(compression):
    # A 512-row image spans many line blocks (16 rows per ZIP block, 32 per PIZ block), so
    # several threads really compress it in parallel.
    layers = _layers(h=512, w=64, seed=3)
    before = OpenEXR.global_thread_count()
    encoded = []
    for threads in (0, 1, 2, 4):
        with exr_threads(threads):
            assert OpenEXR.global_thread_count() == threads
            encoded.append(encode_example(layers, compression))
        assert OpenEXR.global_thread_count() == before  # restored: forked children must not inherit a pool
    assert all(e == encoded[0] for e in encoded[1:])
    assert decode_example(encoded[0])["depth_back"].shape == (512, 64, 1)


def test_file_has_the_documented_channel_names_types_and_compression(tmp_path):
    path = tmp_path / "e.exr"
    write_example(path, _layers(), compression="zip")
    with OpenEXR.File(str(path), separate_channels=True) as f:
        header, channels = f.header(), f.channels()
        assert header["compression"] == OpenEXR.ZIP_COMPRESSION
        assert header["dataprep_schema"] == schema.SCHEMA_VERSION
        names = set(channels)
        types = {name: ch.pixels.dtype for name, ch in channels.items()}
    assert {"rgb.R", "rgb.A", "mask.v", "albedo_back.g", "normal_front.x", "depth_back.z"} <= names
    assert types["depth_front.z"] == np.float32 and types["normal_back.z"] == np.float16
    # Only the shaded picture uses colour suffixes that lossy codecs would quantise.
    data = [n for n in names if not n.startswith("rgb.")]
    assert all(n.rsplit(".", 1)[1] in ("x", "y", "z", "r", "g", "b", "v") for n in data)


@pytest.mark.parametrize("codec", ["dwaa", "dwab", "b44", "pxr24", "lzma"])
def test_lossy_or_unknown_codecs_are_refused(codec):
    with pytest.raises(ValueError, match="lossless"):
        encode_example(_layers(), compression=codec)


def test_truncated_file_names_the_file(tmp_path):
    path = tmp_path / "broken.exr"
    path.write_bytes(encode_example(_layers())[:300])
    with pytest.raises(ExrError, match="broken.exr"):
        read_example(path)


def test_missing_channel_of_a_layer_is_an_error(tmp_path):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {"normal_front.x": np.zeros((2, 2), np.float16), "normal_front.y": np.zeros((2, 2), np.float16)}
    path = tmp_path / "partial.exr"
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))
    with pytest.raises(ExrError, match=r"partial.exr.*normal_front.*normal_front.z"):
        read_example(path)


def test_reader_imports_neither_mitsuba_nor_drjit():
    code = ("import sys, dataprep.format.exr, dataprep.format.schema; "
            "bad = [m for m in ('mitsuba', 'drjit', 'trimesh') if m in sys.modules]; print(bad); "
            "sys.exit(1 if bad else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
