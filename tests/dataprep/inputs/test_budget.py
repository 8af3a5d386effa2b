"""Memory estimates from headers, before decoding (issue 23, item 2): hand-computed values on
files written here, the checks refusing and accepting around the budget, and the budget's
default read from /proc/meminfo and cgroup files (fakes written here)."""
from __future__ import annotations

import json
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from dataprep.inputs import budget
from dataprep.format.sizes import format_bytes
from dataprep.inputs.budget import (Estimate, check_hdri, check_scan, default_worker_memory,
                             hdri_estimate, machine_memory, scan_estimate)
from dataprep.jobs.spec import ImageSpec, JobSpec
from dataprep.render.points import PointSettings
from dataprep.inputs.scan import ScanError
from dataprep.inputs.scans import discover_scans, source_for_path

QUAD = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"
GiB = 1 << 30


def png_declaring(width: int, height: int, colour_type: int = 2) -> bytes:
    """A PNG whose IHDR says width x height (8-bit RGB by default) and whose IDAT holds only the
    start of a zlib stream: its header reads, its pixels would not decode. A few hundred bytes."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 4096)[:64])
            + chunk(b"IEND", b""))


def obj_scan(folder: Path, texture: bytes, name: str = "tex.png") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_bytes(texture)
    (folder / "person.mtl").write_text(f"newmtl skin\nmap_Kd {name}\n")
    (folder / "person.obj").write_text("mtllib person.mtl\nusemtl skin\n" + QUAD)
    return folder


def job(resolution=64, surface=1000, near_per_sigma=100, uniform=50) -> JobSpec:
    return JobSpec(image=ImageSpec(resolution=resolution),
                   points=PointSettings(surface=surface, near_per_sigma=near_per_sigma, uniform=uniform))


def test_format_bytes():
    assert format_bytes(0) == "0 B"
    assert format_bytes(1536) == "1.5 KiB"
    assert format_bytes(7.2 * GiB) == "7.2 GiB"
    assert format_bytes(3 * GiB) == "3.0 GiB"


def test_a_12000_squared_png_is_estimated_from_its_header_alone(tmp_path):
    folder = obj_scan(tmp_path / "scans" / "person", png_declaring(12000, 12000))
    assert (folder / "tex.png").stat().st_size < 1024
    spec = job()
    start = time.perf_counter()
    estimate = scan_estimate(source_for_path(folder), spec)
    assert time.perf_counter() - start < 0.5
    obj_bytes = (folder / "person.obj").stat().st_size
    points = 1000 + 2 * 100 + 50
    expected = {
        "renderer": budget.RENDERER_BASE,
        "texture tex.png 12000x12000": 12000 * 12000 * budget.TEXEL_BYTES,
        f"mesh person.obj ({format_bytes(obj_bytes)} of OBJ)": obj_bytes * budget.MESH_FILE_FACTOR,
        f"points ({points} per example)": budget.IN_FLIGHT * points * budget.POINT_BYTES,
        "images (64x64)": budget.IN_FLIGHT * 64 * 64 * budget.PIXEL_BYTES,
    }
    assert estimate.parts == expected
    assert estimate.bytes == sum(expected.values())
    assert estimate.describe().startswith(f"{format_bytes(estimate.bytes)} (texture tex.png 12000x12000: "
                                          f"{format_bytes(12000 * 12000 * budget.TEXEL_BYTES)}, renderer: ")


def test_check_scan_refuses_over_the_budget_and_accepts_at_it(tmp_path):
    folder = obj_scan(tmp_path / "scans" / "person", png_declaring(12000, 12000))
    source = source_for_path(folder)
    need = scan_estimate(source, job()).bytes
    assert check_scan(source, job(), need).bytes == need
    with pytest.raises(ScanError) as refused:
        check_scan(source, job(), need - 1)
    assert refused.value.path == folder / "person.obj"
    reason = refused.value.reason
    assert reason.startswith(f"needs an estimated {format_bytes(need)} (texture tex.png 12000x12000: ")
    assert reason.endswith(f"to load and render, over the worker memory budget of {format_bytes(need - 1)} "
                           "(--worker-memory)")


def test_every_texture_a_scan_may_read_is_counted(tmp_path):
    # The sidecar's albedo and the MTL's map: both decoded by the loader (trimesh reads the map).
    folder = obj_scan(tmp_path / "scans" / "person", png_declaring(2048, 1024))
    (folder / "albedo.png").write_bytes(png_declaring(4096, 4096, colour_type=6))      # RGBA: RGB when decoded
    (folder / "scan.toml").write_text('albedo = "albedo.png"\n')
    parts = scan_estimate(discover_scans(tmp_path / "scans")[0], job()).parts
    assert parts["texture albedo.png 4096x4096"] == 4096 * 4096 * budget.TEXEL_BYTES
    assert parts["texture tex.png 2048x1024"] == 2048 * 1024 * budget.TEXEL_BYTES
    # A loose texture, when the mesh names none.
    loose = tmp_path / "loose" / "body"
    loose.mkdir(parents=True)
    (loose / "body.obj").write_text(QUAD)
    (loose / "body_albedo.png").write_bytes(png_declaring(3000, 2000))
    parts = scan_estimate(source_for_path(loose), job()).parts
    assert parts["texture body_albedo.png 3000x2000"] == 3000 * 2000 * budget.TEXEL_BYTES


def test_a_ply_is_estimated_from_its_header_counts(tmp_path):
    folder = tmp_path / "scans" / "cloud"
    folder.mkdir(parents=True)
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 70000\nproperty float x\nproperty float y\n"
              "property float z\nelement face 130000\nproperty list uchar int vertex_indices\nend_header\n")
    (folder / "cloud.ply").write_bytes(header.encode())       # no body: the estimate reads the header only
    parts = scan_estimate(source_for_path(folder), job(surface=0, near_per_sigma=0, uniform=0)).parts
    assert parts["mesh cloud.ply (70000 vertices, 130000 faces)"] == (70000 * budget.VERTEX_BYTES
                                                                       + 130000 * budget.FACE_BYTES)
    assert not any(name.startswith("points") for name in parts)


def _glb_with_image(image: bytes, count: int = 3) -> bytes:
    positions = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)
    blob = positions + image + b"\0" * (-len(image) % 4)
    document = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
                "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
                "images": [{"bufferView": 1, "mimeType": "image/png", "name": "skin"}],
                "buffers": [{"byteLength": len(blob)}],
                "bufferViews": [{"buffer": 0, "byteLength": 36},
                                {"buffer": 0, "byteOffset": 36, "byteLength": len(image)}],
                "accessors": [{"bufferView": 0, "componentType": 5126, "count": count, "type": "VEC3"}]}
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    chunks = (struct.pack("<II", len(text), 0x4E4F534A) + text
              + struct.pack("<II", len(blob), 0x004E4942) + blob)
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


def test_a_glb_image_is_estimated_from_its_header_in_the_buffer_view(tmp_path):
    folder = tmp_path / "scans" / "thing"
    folder.mkdir(parents=True)
    (folder / "thing.glb").write_bytes(_glb_with_image(png_declaring(8192, 4096)))
    parts = scan_estimate(source_for_path(folder), job()).parts
    assert parts["texture skin 8192x4096"] == 8192 * 4096 * budget.TEXEL_BYTES
    assert parts["mesh thing.glb (3 vertices, 1 faces)"] == 3 * budget.VERTEX_BYTES + 1 * budget.FACE_BYTES
    # A count its bytes cannot back is refused, not estimated.
    (folder / "thing.glb").write_bytes(_glb_with_image(png_declaring(16, 16), count=10 ** 9))
    with pytest.raises(ScanError, match="accessor 0: 1000000000 elements need"):
        scan_estimate(source_for_path(folder), job())


def test_points_and_resolution_are_part_of_the_estimate(tmp_path):
    folder = obj_scan(tmp_path / "scans" / "person", png_declaring(16, 16))
    small = scan_estimate(source_for_path(folder), job(resolution=64, surface=1000))
    large = scan_estimate(source_for_path(folder), job(resolution=512, surface=10 ** 7))
    assert large.bytes - small.bytes == (budget.IN_FLIGHT * (512 ** 2 - 64 ** 2) * budget.PIXEL_BYTES
                                         + budget.IN_FLIGHT * (10 ** 7 - 1000) * budget.POINT_BYTES)


def test_hdri_estimates_from_the_exr_and_radiance_headers(tmp_path):
    exr = tmp_path / "sky.exr"
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {"RGB": np.ones((32, 64, 3), np.float32)}) as f:
        f.write(str(exr))
    assert hdri_estimate(exr).bytes == 64 * 32 * budget.HDRI_TEXEL_BYTES
    hdr = tmp_path / "huge.hdr"
    hdr.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 8192 +X 16384\n" + b"\0" * 64)   # no pixels
    estimate = hdri_estimate(hdr)
    assert estimate == Estimate(16384 * 8192 * budget.HDRI_TEXEL_BYTES,
                                {"HDRI huge.hdr 16384x8192": 16384 * 8192 * budget.HDRI_TEXEL_BYTES})
    assert check_hdri(hdr, estimate.bytes) == estimate
    with pytest.raises(ScanError, match=r"huge\.hdr: needs an estimated .* over the worker memory budget of "
                                        r"1\.0 GiB \(--worker-memory\)") as refused:
        check_hdri(hdr, GiB)
    assert refused.value.path == hdr
    (tmp_path / "bad.hdr").write_bytes(b"#?RADIANCE\n\nnonsense\n")
    with pytest.raises(ScanError, match=r"bad\.hdr: unreadable HDRI header"):
        hdri_estimate(tmp_path / "bad.hdr")


def _fake_system(tmp_path: Path, total_kb: int, cgroup_lines: list[str], limits: dict[str, str]):
    tmp_path.mkdir(parents=True)
    meminfo = tmp_path / "meminfo"
    meminfo.write_text(f"MemTotal:       {total_kb} kB\nMemFree:        1 kB\n")
    proc_cgroup = tmp_path / "cgroup"
    proc_cgroup.write_text("\n".join(cgroup_lines) + "\n")
    root = tmp_path / "sys_fs_cgroup"
    for relative, value in limits.items():
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / relative).write_text(value + "\n")
    return {"meminfo": meminfo, "proc_cgroup": proc_cgroup, "cgroup_root": root}


def test_machine_memory_takes_the_smaller_of_memtotal_and_the_cgroup_limit(tmp_path):
    total = 24 * 1024 * 1024      # kB
    v2 = _fake_system(tmp_path / "a", total, ["0::/job/worker"], {"job/worker/memory.max": "max",
                                                                  "job/memory.max": str(3 * GiB)})
    assert machine_memory(**v2) == 3 * GiB            # a parent's limit holds its children too
    unlimited = _fake_system(tmp_path / "b", total, ["0::/"], {"memory.max": "max"})
    assert machine_memory(**unlimited) == total * 1024
    v1 = _fake_system(tmp_path / "c", total, ["12:cpu,cpuacct:/x", "11:memory:/docker/abc"],
                      {"memory/docker/abc/memory.limit_in_bytes": str(2 * GiB)})
    assert machine_memory(**v1) == 2 * GiB
    v1_unlimited = _fake_system(tmp_path / "d", total, ["11:memory:/"],
                                {"memory/memory.limit_in_bytes": "9223372036854771712"})
    assert machine_memory(**v1_unlimited) == total * 1024
    larger = _fake_system(tmp_path / "e", total, ["0::/"], {"memory.max": str(64 * GiB)})
    assert machine_memory(**larger) == total * 1024
    assert machine_memory() > 0                          # this machine


def test_default_worker_memory_keeps_a_reserve_for_the_main_process():
    assert default_worker_memory(2, memory=24 * GiB) == (24 * GiB - budget.MAIN_RESERVE_MAX) // 2
    assert default_worker_memory(1, memory=3 * GiB) == 3 * GiB - budget.MAIN_RESERVE_MIN
    assert default_worker_memory(4, memory=8 * GiB) == (8 * GiB - GiB) // 4         # 1/8 of it
    assert default_worker_memory(0, memory=8 * GiB) == default_worker_memory(1, memory=8 * GiB)
    assert default_worker_memory(2) == default_worker_memory(2, memory=machine_memory())
