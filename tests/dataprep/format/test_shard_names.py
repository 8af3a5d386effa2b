"""Any scan name works in a shard (docs/shards.md, "Member names"): write_shard writes pax, so a
key of any length and any Unicode reads back through iter_members, plain tarfile, webdataset and
the model's loader, while a shard of short ASCII names keeps the bytes of a USTAR one."""
from __future__ import annotations

import io
import json
import tarfile
import tomllib
from pathlib import Path

import pytest
import webdataset as wds

from conftest import synth_person_shards
from dataprep.format.shards import iter_members, write_shard
from model.data import ShardDataset

ROOT = Path(__file__).resolve().parents[3]

# Scan ids as the render job forms keys from them (<scan_id>_v<view>); each breaks USTAR's
# 100-byte name field, and the last three are not ASCII.
LONG_IDS = {
    "ascii_120": "a" * 120,
    "umlaut_46": "ü" * 46,                        # 92 bytes: 102 with "_v000.json"
    "cjk": "人体扫描数据集" * 6,                     # 42 characters, 126 bytes
    "bytes_250": "é" * 100 + "scan" * 12 + "x" * 2,  # 250 bytes
}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """A ci_tiny shard (render_jobs/ci_tiny.toml, the synthetic person): two real examples."""
    root = tmp_path_factory.mktemp("names")
    job = tomllib.loads((ROOT / "render_jobs" / "ci_tiny.toml").read_text())
    return synth_person_shards(root, job) / "shard-000000.tar"


def rekeyed(shard: Path, scan_id: str) -> dict[str, dict[str, bytes]]:
    """The shard's examples under keys of ``scan_id``, their JSON example_id changed to match."""
    out = {}
    for key, members in iter_members(shard):
        view = key.rsplit("_v", 1)[1]
        new = f"{scan_id}_v{view}"
        meta = json.loads(members["json"])
        meta["example_id"] = new
        out[new] = {**members, "json": json.dumps(meta, sort_keys=True).encode()}
    return out


def ustar_bytes(examples: dict[str, dict[str, bytes]]) -> bytes:
    """What the writer wrote before pax: the same members and fields, tarfile.USTAR_FORMAT."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for key in sorted(examples):
            for ext in sorted(examples[key]):
                info = tarfile.TarInfo(f"{key}.{ext}")
                info.size, info.mtime, info.mode, info.uid, info.gid = len(examples[key][ext]), 0, 0o644, 0, 0
                info.uname = info.gname = ""
                tar.addfile(info, io.BytesIO(examples[key][ext]))
    return buffer.getvalue()


@pytest.mark.parametrize("label", sorted(LONG_IDS))
def test_long_and_unicode_names_round_trip(rendered, tmp_path, label):
    scan_id = LONG_IDS[label]
    examples = rekeyed(rendered, scan_id)
    names = sorted(f"{key}.{ext}" for key in examples for ext in examples[key])
    assert max(len(n.encode()) for n in names) > 100           # USTAR cannot hold them
    with pytest.raises(ValueError):
        ustar_bytes(examples)
    shard = tmp_path / "shard-000000.tar"
    write_shard(shard, examples)

    assert dict(iter_members(shard)) == examples
    with tarfile.open(shard) as tar:
        members = tar.getmembers()
        assert [m.name for m in members] == names
        assert all(m.pax_headers.get("path") == m.name for m in members)   # carried by a pax record
        assert all(tar.extractfile(m).read() == examples[m.name.partition(".")[0]][m.name.partition(".")[2]]
                   for m in members)

    samples = list(wds.WebDataset(str(shard), shardshuffle=False, empty_check=False))
    assert [s["__key__"] for s in samples] == sorted(examples)
    for sample in samples:
        assert {ext: sample[ext] for ext in ("exr", "json", "npz")} == examples[sample["__key__"]]

    loaded = list(ShardDataset(shard, resolution=32, depth_scale_m=0.25, surface_points=8, near_points=8))
    assert [e["key"] for e in loaded] == sorted(examples)


def test_short_ascii_names_keep_the_ustar_bytes(rendered, tmp_path):
    """A rendered shard (short ASCII keys) rewritten by write_shard is byte for byte the shard the
    USTAR writer made, and so is a mixed-length synthetic one of short names only."""
    examples = dict(iter_members(rendered))
    assert all(len(f"{k}.{e}".encode()) <= 100 and k.isascii() for k in examples for e in examples[k])
    write_shard(tmp_path / "again.tar", examples)
    again = (tmp_path / "again.tar").read_bytes()
    assert again == ustar_bytes(examples)
    assert again == rendered.read_bytes()
    assert b"PaxHeader" not in again
    edge = {"k" * 95: {"exr": b"x" * 700, "json": b"{}"}, "b": {"npz": b""}}   # "k"*95 + ".json": 100 bytes
    write_shard(tmp_path / "edge.tar", edge)
    assert (tmp_path / "edge.tar").read_bytes() == ustar_bytes(edge)


def test_long_names_are_deterministic(rendered, tmp_path):
    examples = rekeyed(rendered, LONG_IDS["bytes_250"])
    first = write_shard(tmp_path / "a.tar", examples)
    second = write_shard(tmp_path / "b.tar", dict(reversed(list(examples.items()))))
    assert first == second and (tmp_path / "a.tar").read_bytes() == (tmp_path / "b.tar").read_bytes()
