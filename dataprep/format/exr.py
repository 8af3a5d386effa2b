"""EXR read/write for one example, driven by :mod:`dataprep.format.schema` (numpy + OpenEXR only)."""
from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import OpenEXR

from dataprep.format.schema import LAYERS_BY_NAME, LOSSLESS_COMPRESSIONS, SCHEMA_VERSION

_COMPRESSION = {
    "none": OpenEXR.NO_COMPRESSION, "rle": OpenEXR.RLE_COMPRESSION, "zips": OpenEXR.ZIPS_COMPRESSION,
    "zip": OpenEXR.ZIP_COMPRESSION, "piz": OpenEXR.PIZ_COMPRESSION,
}
SCHEMA_ATTRIBUTE = "dataprep_schema"


class ExrError(ValueError):
    """An EXR that does not hold a valid example; the message names the source and the reason."""


@contextlib.contextmanager
def exr_threads(count: int):
    """Within the block, OpenEXR compresses an image's line blocks on ``count`` threads (0: on
    the caller's); the previous count is restored after it.

    The bytes do not depend on the count (blocks are compressed independently and written in
    order; tests/dataprep/format/test_exr.py checks it); a render worker gives it the cores its renderer has
    (docs/performance.md, "What was optimised, and by how much"). Restoring
    matters: OpenEXR's pool is process-global, and a process that forks while it holds threads
    (a torch DataLoader after rendering in the same process) leaves the children's decoders
    waiting forever for threads that were not copied.
    """
    before = OpenEXR.global_thread_count()
    OpenEXR.set_global_thread_count(count)
    try:
        yield
    finally:
        OpenEXR.set_global_thread_count(before)


def encode_example(layers: dict[str, np.ndarray], compression: str = "zip") -> bytes:
    """Layers (name -> (H, W) or (H, W, C) array, names from the schema) -> EXR file bytes."""
    if compression not in LOSSLESS_COMPRESSIONS:
        raise ValueError(f"EXR compression {compression!r} is not allowed: geometry needs a lossless "
                         f"codec, one of {LOSSLESS_COMPRESSIONS}")
    channels = {}
    shape = None
    for name, array in layers.items():
        layer = LAYERS_BY_NAME[name]
        array = np.asarray(array)
        array = array.reshape(*array.shape[:2], -1)
        if array.shape[-1] != len(layer.channels):
            raise ValueError(f"layer {name!r} needs {len(layer.channels)} channels, got {array.shape[-1]}")
        if shape is not None and array.shape[:2] != shape:
            raise ValueError(f"layer {name!r} is {array.shape[:2]}, other layers are {shape}")
        shape = array.shape[:2]
        for i, exr_name in enumerate(layer.exr_names):
            channels[exr_name] = np.ascontiguousarray(array[..., i].astype(layer.dtype))
    header = {"compression": _COMPRESSION[compression], "type": OpenEXR.scanlineimage,
              SCHEMA_ATTRIBUTE: SCHEMA_VERSION}
    buffer = io.BytesIO()
    with OpenEXR.File(header, channels) as exr:  # note: File() takes ownership of the dict
        exr.write(buffer)
    return buffer.getvalue()


def write_example(path: Path, layers: dict[str, np.ndarray], compression: str = "zip") -> None:
    Path(path).write_bytes(encode_example(layers, compression))


def decode_example(data: bytes, source: str = "<bytes>", *, planar: bool = False) -> dict[str, np.ndarray]:
    """EXR bytes -> {layer name: (H, W, C) float32}; every schema layer present must be complete.

    ``planar=True`` gives each layer as (C, H, W) in its stored precision (float16 or float32)
    instead: the channels as OpenEXR decodes them, without the interleaving copy and the float32
    conversion (the model's loader converts on its own, channel-first; docs/performance.md).
    """
    try:
        with OpenEXR.File(io.BytesIO(data), separate_channels=True) as exr:
            header = exr.header()
            channels = {name: np.asarray(ch.pixels) for name, ch in exr.channels().items()}
    except Exception as error:  # OpenEXR raises plain RuntimeError/OSError for truncation etc.
        raise ExrError(f"{source}: not a readable EXR ({error})") from error
    version = header.get(SCHEMA_ATTRIBUTE)
    if version is not None and str(version).split(".")[0] != SCHEMA_VERSION.split(".")[0]:
        raise ExrError(f"{source}: schema version {version}, this reader understands {SCHEMA_VERSION}")
    layers = {}
    for name, layer in LAYERS_BY_NAME.items():
        present = [n for n in layer.exr_names if n in channels]
        if not present:
            continue
        if len(present) != len(layer.exr_names):
            missing = sorted(set(layer.exr_names) - set(present))
            raise ExrError(f"{source}: layer {name!r} is missing channels {missing}")
        if planar:
            layers[name] = np.stack([channels[n] for n in layer.exr_names], axis=0)
        else:
            layers[name] = np.stack([channels[n].astype(np.float32) for n in layer.exr_names], axis=-1)
    if not layers:
        raise ExrError(f"{source}: no channel of the dataprep schema found ({sorted(channels)[:8]})")
    return layers


def read_example(path: Path) -> dict[str, np.ndarray]:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ExrError(f"{path}: cannot read ({error.strerror})") from error
    return decode_example(data, str(path))
