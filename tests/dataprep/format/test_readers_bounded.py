"""The shard readers (dataprep.format.shards.iter_members, dataprep.checks.verify, model.data) refuse what a
hand-made shard claims instead of allocating it: a 1 TB member in a 1.5 KB tar, a GNU sparse
8 GiB member, an npz deflating to 4 GiB, a JSON nested 100,000 deep.

Every case is read in one child process whose address space is capped (RLIMIT_AS, CAP bytes:
the imports of torch, model.data and dataprep.checks.verify peak at ~0.65 GB of it), so a reader that
allocates what a file claims fails with MemoryError or dies there, and the test fails, instead
of exhausting this machine. ``test_the_cap_holds`` shows the cap is in force."""
from __future__ import annotations

import io
import json
import resource
import struct
import subprocess
import sys
import tarfile
import tomllib
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from conftest import synth_person_shards
from dataprep.format.shards import iter_members, write_shard

ROOT = Path(__file__).resolve().parents[3]
CAP = 2 << 30
GiB = 1 << 30

# Reads each folder given on the command line with the three readers and prints one JSON line per
# folder, flushed, so a child that dies still says which folders it finished.
CHILD = r"""
import json, sys
from pathlib import Path
from dataprep.format.shards import iter_members
from dataprep.checks.verify import verify_dataset
from model.data import ShardDataset

def loader(folder, skip):
    dataset = ShardDataset(folder, resolution=32, depth_scale_m=0.25, surface_points=16, near_points=16,
                           skip_corrupt=skip)
    try:
        keys = [example["key"] for example in dataset]
    except Exception as error:
        return {"error": type(error).__name__, "message": str(error)}
    return {"keys": keys, "skipped": dataset.skipped}

for folder in map(Path, sys.argv[1:]):
    result = {"folder": folder.name}
    try:
        result["iter_members"] = {"keys": [key for key, _ in iter_members(folder / "shard-000000.tar")]}
    except Exception as error:
        result["iter_members"] = {"error": type(error).__name__, "message": str(error)}
    report = verify_dataset(folder)
    result["verify"] = report.problems
    result["loader_skip"] = loader(folder, True)
    result["loader_strict"] = loader(folder, False)
    print(json.dumps(result), flush=True)
"""


def _cap() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (CAP, CAP))


def run_capped(args: list[str], code: str = CHILD) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, preexec_fn=_cap, capture_output=True,
                          text=True, timeout=300)


# ------------------------------------------------------------------------------------ hand-made shards

def _checksum(header: bytearray) -> bytearray:
    header[148:156] = b" " * 8
    header[148:156] = b"%06o\0 " % tarfile.calc_chksums(bytes(header))[0]
    return header


def tar_claiming_one_terabyte() -> bytes:
    """1.5 KB: a GNU header whose size field (base-256) says 1 TB, then 1 KB of data."""
    info = tarfile.TarInfo("huge_v000.exr")
    info.size = 1 << 40
    return info.tobuf(tarfile.GNU_FORMAT) + bytes(1024)


def tar_with_gnu_sparse_member() -> bytes:
    """An old-GNU sparse member ('S') of 8 GiB whose only stored data is its last 512 bytes."""
    info = tarfile.TarInfo("sparse_v000.exr")
    info.size = 512
    header = bytearray(info.tobuf(tarfile.GNU_FORMAT))
    header[156:157] = tarfile.GNUTYPE_SPARSE
    header[386:398] = tarfile.itn(8 * GiB - 512, 12, tarfile.GNU_FORMAT)    # first map entry: offset
    header[398:410] = tarfile.itn(512, 12, tarfile.GNU_FORMAT)              # and its stored bytes
    header[482] = 0                                                         # no extension blocks
    header[483:495] = tarfile.itn(8 * GiB, 12, tarfile.GNU_FORMAT)          # the expanded size
    return bytes(_checksum(header)) + b"\1" * 512 + bytes(1024)


def npz_bomb(array_bytes: int = 4 * GiB) -> bytes:
    """A valid npz (np.load reads it) of one float32 array of zeros, ``array_bytes`` bytes (plus
    its 128-byte .npy header), deflated to ~4 MB. Written by hand: zipfile cannot take pre-deflated
    data, and deflating 4 GiB costs ~10 s, so one 64 MiB block of zeros is deflated once after a
    full flush (which resets the compressor's history) and repeated. ZIP64 sizes, as zipfile
    writes them for members of 4 GiB and more."""
    chunk = 64 << 20
    assert array_bytes % chunk == 0
    size = array_bytes + 128
    magic = np.lib.format.magic(1, 0)
    header = np.lib.format.header_data_from_array_1_0(np.zeros(0, np.float32))
    header["shape"] = (array_bytes // 4,)
    text = repr(header).encode("latin1")
    pad = 128 - len(magic) - 2 - len(text) - 1
    head = magic + struct.pack("<H", 128 - len(magic) - 2) + text + b" " * pad + b"\n"
    assert len(head) == 128
    zeros = bytes(chunk)
    compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = compressor.compress(bytes(head)) + compressor.flush(zlib.Z_FULL_FLUSH)
    block = compressor.compress(zeros) + compressor.flush(zlib.Z_FULL_FLUSH)
    assert block == compressor.compress(zeros) + compressor.flush(zlib.Z_FULL_FLUSH)
    count = array_bytes // chunk
    stream = first + block * count + compressor.flush()
    crc = zlib.crc32(head)
    for _ in range(count):
        crc = zlib.crc32(zeros, crc)
    name = b"surface_xyz.npy"
    extra = struct.pack("<HHQQ", 1, 16, size, len(stream))
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 45, 0, 8, 0, 0x21, crc, 0xFFFFFFFF, 0xFFFFFFFF, len(name),
                        len(extra)) + name + extra
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 45, 45, 0, 8, 0, 0x21, crc, 0xFFFFFFFF, 0xFFFFFFFF,
                          len(name), len(extra), 0, 0, 0, 0, 0) + name + extra
    offset = len(local) + len(stream)
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), offset, 0)
    return local + stream + central + end


def deep_json(depth: int = 100_000) -> bytes:
    return b"[" * depth + b"]" * depth


@pytest.fixture(scope="module")
def real_members(tmp_path_factory) -> dict:
    """The members of a rendered ci_tiny shard (two 32x32 examples of the synthetic person)."""
    root = tmp_path_factory.mktemp("bounded")
    job = tomllib.loads((ROOT / "render_jobs" / "ci_tiny.toml").read_text())
    shards = synth_person_shards(root, job)
    return {"dir": shards, "members": dict(iter_members(shards / "shard-000000.tar"))}


def _folder(base: Path, name: str, data: bytes | None = None, examples: dict | None = None) -> Path:
    folder = base / name
    folder.mkdir()
    if examples is not None:
        write_shard(folder / "shard-000000.tar", examples)
    else:
        (folder / "shard-000000.tar").write_bytes(data)
    return folder


@pytest.fixture(scope="module")
def results(real_members, tmp_path_factory) -> dict:
    """Each case's readings, from one capped child."""
    base = tmp_path_factory.mktemp("cases")
    members = real_members["members"]
    first = sorted(members)[0]

    def with_member(ext: str, data: bytes) -> dict:
        return {**members, first: {**members[first], ext: data}}

    folders = [
        _folder(base, "good", examples=members),
        _folder(base, "terabyte", tar_claiming_one_terabyte()),
        _folder(base, "sparse", tar_with_gnu_sparse_member()),
        _folder(base, "npz_bomb", examples=with_member("npz", npz_bomb())),
        _folder(base, "deep_json", examples=with_member("json", deep_json())),
    ]
    done = run_capped([str(f) for f in folders])
    out = {}
    for line in done.stdout.splitlines():
        entry = json.loads(line)
        out[entry.pop("folder")] = entry
    out["_child"] = done
    out["_first"] = first
    return out


def case(results, name: str) -> dict:
    child = results["_child"]
    assert name in results, (f"the capped child died before finishing {name!r} (exit {child.returncode}):\n"
                             f"{child.stderr[-3000:]}")
    return results[name]


def test_the_cap_holds():
    done = run_capped([], code="import numpy as np\ntry:\n    np.ones(3 << 30, np.uint8)\nexcept MemoryError:\n"
                                "    print('refused')\n")
    assert done.stdout.strip() == "refused", (done.returncode, done.stderr[-2000:])


def test_a_good_shard_reads_under_the_cap(results):
    good = case(results, "good")
    keys = sorted(k for k in case(results, "good")["iter_members"]["keys"])
    assert len(keys) == 2 and good["loader_strict"]["keys"] == keys and good["loader_skip"]["skipped"] == 0
    # (no manifest in these folders: verify says so, and nothing else)
    assert good["verify"] == ["manifest.json: missing"], good["verify"]


def _refused(entry: dict, *phrases: str) -> None:
    """iter_members raised ShardError, verify reported it naming the shard, the loader raised
    CorruptExampleError (strict) and counted one skip (skip_corrupt); every message holds ``phrases``."""
    assert entry["iter_members"].get("error") == "ShardError", entry["iter_members"]
    strict = entry["loader_strict"]
    assert strict.get("error") == "CorruptExampleError" and "shard-000000.tar" in strict["message"], strict
    assert entry["loader_skip"].get("skipped") == 1, entry["loader_skip"]
    shard_problems = [p for p in entry["verify"] if p.startswith("shard-000000.tar: ")]
    assert shard_problems, entry["verify"]
    for phrase in phrases:
        assert phrase in entry["iter_members"]["message"] and phrase in strict["message"], (phrase, entry)
        assert any(phrase in p for p in shard_problems), (phrase, shard_problems)


def test_one_terabyte_claim_in_a_small_tar(results):
    entry = case(results, "terabyte")
    _refused(entry, "'huge_v000.exr'", "truncated", str(1 << 40))
    assert entry["loader_skip"]["keys"] == []


def test_gnu_sparse_member(results):
    entry = case(results, "sparse")
    _refused(entry, "'sparse_v000.exr'", "sparse")


def test_npz_deflating_to_four_gib(results):
    entry = case(results, "npz_bomb")
    first = results["_first"]
    assert entry["iter_members"]["keys"] == sorted(entry["iter_members"]["keys"]) and len(entry["iter_members"]["keys"]) == 2
    strict = entry["loader_strict"]
    assert strict.get("error") == "CorruptExampleError" and first in strict["message"], strict
    assert "npz" in strict["message"] and str(4 * GiB + 128) in strict["message"], strict
    assert entry["loader_skip"]["skipped"] == 1 and first not in entry["loader_skip"]["keys"]
    assert len(entry["loader_skip"]["keys"]) == 1
    named = [p for p in entry["verify"] if p.startswith(f"shard-000000.tar: {first}: ") and f"{first}.npz" in p]
    assert named and str(4 * GiB + 128) in named[0], entry["verify"]


def test_json_nested_100000_deep(results):
    entry = case(results, "deep_json")
    first = results["_first"]
    strict = entry["loader_strict"]
    assert strict.get("error") == "CorruptExampleError" and first in strict["message"], strict
    assert "nested too deeply" in strict["message"], strict
    assert entry["loader_skip"]["skipped"] == 1 and len(entry["loader_skip"]["keys"]) == 1
    assert any(p.startswith(f"shard-000000.tar: {first}: {first}.json") and "nested too deeply" in p
               for p in entry["verify"]), entry["verify"]


def test_the_hand_made_files_are_what_they_claim(tmp_path):
    """The cases are real: tarfile sees a 1 TB regular member and an 8 GiB sparse one, and the npz
    is a valid 4 GiB array (read here through np.load's own header parser, without its data)."""
    (tmp_path / "t.tar").write_bytes(tar_claiming_one_terabyte())
    with tarfile.open(tmp_path / "t.tar") as tar:
        info = tar.next()   # (the next one would be "unexpected end of data": the 1 TB are not there)
        assert info.isfile() and info.size == 1 << 40 and (tmp_path / "t.tar").stat().st_size == 1536
    (tmp_path / "s.tar").write_bytes(tar_with_gnu_sparse_member())
    with tarfile.open(tmp_path / "s.tar") as tar:
        (info,) = tar.getmembers()
        assert info.issparse() and info.size == 8 * GiB and info.sparse[0] == (8 * GiB - 512, 512)
    bomb = npz_bomb()
    assert len(bomb) < 18 << 20
    with zipfile.ZipFile(io.BytesIO(bomb)) as archive:
        (info,) = archive.infolist()
        assert info.file_size == 4 * GiB + 128
        with archive.open(info) as fp:
            assert np.lib.format.read_magic(fp) == (1, 0)
            shape, _, dtype = np.lib.format.read_array_header_1_0(fp)
            assert shape == (GiB,) and dtype == np.float32
            assert fp.read(1 << 20) == bytes(1 << 20)   # inflates to zeros
