"""Fuzz the shard readers with mutated real shards: ``dataprep verify`` and the model's loader must
survive any bytes (docs/shards.md, "Reading").

A ci_tiny shard (render_jobs/ci_tiny.toml, the synthetic person: two 32x32 examples) is mutated
SHARD_FUZZ_MUTATIONS times (default 2,000; seed SHARD_FUZZ_SEED, default 0) with a seeded numpy
generator: bit flips, byte overwrites, truncation, inserted and deleted bytes, tar header field
edits (size, type, name, mode, ... with the checksum made right again most of the time), pax
records spliced in (huge sizes, sparse maps, long paths), and member-level mutations of the
json/npz/exr bytes (bytes and meaning: NaN cameras, deep JSON, npy shapes, EXR data windows)
re-packed into a valid tar. Each mutation is checked in a dataset folder holding it, every other
one with the rendered manifest.json and the rest without:

- ``verify_dataset`` raises nothing, every problem starts with the shard's name or
  ``manifest.json``, none is a MemoryError, and with the manifest a changed shard is never ok;
- the loader (``ShardDataset``, alternately with and without ``skip_corrupt``) raises nothing but
  CorruptExampleError (without skip_corrupt) and ResolutionError (a valid EXR of another size),
  and every tensor it yields is finite.

The mutations run in a child process capped at CAP bytes of address space, so a reader that
allocates what a mutated header claims fails the test instead of exhausting the machine. The
bigger run (10-30 ms a mutation on 2 cores)::

    SHARD_FUZZ_MUTATIONS=50000 .venv/bin/python -m pytest tests/dataprep/format/test_shard_fuzz.py -s

or without pytest, on any rendered dataset folder::

    .venv/bin/python tests/dataprep/format/test_shard_fuzz.py DATASET --count 50000 --seed 1
"""
from __future__ import annotations

import argparse
import io
import json
import os
import re
import resource
import shutil
import struct
import subprocess
import sys
import tarfile
import tempfile
import time
import tomllib
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
SHARD = "shard-000000.tar"
MUTATIONS = int(os.environ.get("SHARD_FUZZ_MUTATIONS", "2000"))
SEED = int(os.environ.get("SHARD_FUZZ_SEED", "0"))
# The readers' own maxima allow a 2 GiB EXR decode (shards.MAX_EXR_DECODED_BYTES) plus its float32
# copy; torch and the rest take ~0.65 GB. Anything past this is an allocation no bound allowed.
CAP = 6 << 30
# Mutated shards are written (and fsynced by write_shard) thousands of times: in memory where we can.
SCRATCH = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None

# ------------------------------------------------------------------------------------ mutations

# (name, offset, length) of the USTAR header fields.
FIELDS = (("name", 0, 100), ("mode", 100, 8), ("uid", 108, 8), ("gid", 116, 8), ("size", 124, 12),
          ("mtime", 136, 12), ("chksum", 148, 8), ("type", 156, 1), ("linkname", 157, 100),
          ("magic", 257, 8), ("uname", 265, 32), ("prefix", 345, 155))
TYPES = b"0125678gxLKSAV\0"


def _fix_checksum(data: bytearray, offset: int) -> None:
    header = data[offset:offset + 512]
    if len(header) < 512:
        return
    header[148:156] = b" " * 8
    data[offset + 148:offset + 156] = b"%06o\0 " % tarfile.calc_chksums(bytes(header))[0]


def _random_number_field(rng, length: int) -> bytes:
    choice = rng.integers(5)
    if choice == 0:     # a plausible octal number of any magnitude
        digits = int(rng.integers(1, length))
        return (("%0" + str(digits) + "o") % int(rng.integers(0, 8 ** min(digits, 20)))).encode()[:length - 1].ljust(
            length, b"\0")
    if choice == 1:     # GNU base-256, up to 2^63
        value = int(rng.integers(0, 1 << 62)) << int(rng.integers(0, 2))
        return tarfile.itn(value, length, tarfile.GNU_FORMAT) if value < 256 ** (length - 1) else b"\x80" + b"\xff" * (
            length - 1)
    if choice == 2:     # negative base-256
        return b"\xff" * length
    if choice == 3:     # garbage
        return rng.integers(0, 256, length, dtype=np.uint8).tobytes()
    return b"\0" * length


def mutate_tar_header(rng, data: bytes, headers: list[int]) -> bytes:
    out = bytearray(data)
    offset = int(rng.choice(headers))
    name, start, length = FIELDS[int(rng.integers(len(FIELDS)))]
    if name == "type":
        value = bytes([TYPES[int(rng.integers(len(TYPES)))]])
    elif name in ("name", "linkname", "uname", "prefix"):
        kind = rng.integers(3)
        if kind == 0:
            value = rng.integers(0, 256, length, dtype=np.uint8).tobytes()
        elif kind == 1:
            value = ("ü" * int(rng.integers(1, length // 2))).encode()[:length].ljust(length, b"\0")
        else:
            value = bytes(out[offset + start:offset + start + length]).replace(b".", b"").ljust(length, b"\0")
    elif name == "magic":
        value = [b"ustar\x0000", b"ustar  \0", b"\0" * 8, b"garbage!"][int(rng.integers(4))]
    else:
        value = _random_number_field(rng, length)
    out[offset + start:offset + start + length] = value[:length]
    if name != "chksum" and rng.random() < 0.85:
        _fix_checksum(out, offset)
    return bytes(out)


def splice_pax(rng, data: bytes, headers: list[int]) -> bytes:
    """Replace one member's header by a pax header (random records) plus a USTAR one."""
    offset = int(rng.choice(headers))
    original = tarfile.TarInfo.frombuf(data[offset:offset + 512], "utf-8", "surrogateescape")
    info = tarfile.TarInfo(original.name)
    info.size, info.mtime, info.mode = original.size, 0, 0o644
    records = [
        {"size": str(int(rng.integers(0, 1 << 62)))},
        {"size": str(original.size + int(rng.integers(-600, 600)))},
        {"GNU.sparse.map": "0,10,20,30", "GNU.sparse.realsize": str(8 << 30)},
        {"GNU.sparse.major": "1", "GNU.sparse.minor": "0", "GNU.sparse.realsize": str(8 << 30),
         "GNU.sparse.name": original.name},
        {"path": "x" * int(rng.integers(1, 3000))},
        {"path": original.name.replace(".", "")},
        {"hdrcharset": "BINARY", "path": original.name},
        {"comment": "y" * int(rng.integers(0, 5000))},
    ]
    info.pax_headers = records[int(rng.integers(len(records)))]
    block = info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")
    if rng.random() < 0.3:   # and lie about the pax block's own size
        block = bytearray(block)
        block[124:136] = _random_number_field(rng, 12)
        _fix_checksum(block, 0)
        block = bytes(block)
    return data[:offset] + block + data[offset + 512:]


def mutate_bytes(rng, data: bytes) -> bytes:
    n = len(data)
    kind = int(rng.integers(5))
    if n == 0:
        return rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    if kind == 0:       # bit flips
        out = bytearray(data)
        for position in rng.integers(0, n, int(rng.integers(1, 9))):
            out[position] ^= 1 << int(rng.integers(8))
        return bytes(out)
    if kind == 1:       # overwrite a run
        start = int(rng.integers(n))
        run = rng.integers(0, 256, int(rng.integers(1, 33)), dtype=np.uint8).tobytes()
        return data[:start] + run + data[start + len(run):]
    if kind == 2:       # truncate
        return data[:int(rng.integers(n))]
    if kind == 3:       # insert
        start = int(rng.integers(n + 1))
        return data[:start] + rng.integers(0, 256, int(rng.integers(1, 65)), dtype=np.uint8).tobytes() + data[start:]
    start = int(rng.integers(n))  # delete a range
    return data[:start] + data[start + int(rng.integers(1, 1025)):]


BAD_NUMBERS = (float("nan"), float("inf"), -float("inf"), 0.0, -1.0, 1e300, 1e-300)


def mutate_json(rng, data: bytes) -> bytes:
    meta = json.loads(data)
    kind = int(rng.integers(8))
    camera = meta.get("camera", {})
    if kind == 0:       # one camera number
        name = ["K", "cam_to_world"][int(rng.integers(2))]
        matrix = camera[name]
        row = int(rng.integers(len(matrix)))
        matrix[row][int(rng.integers(len(matrix[row])))] = BAD_NUMBERS[int(rng.integers(len(BAD_NUMBERS)))]
    elif kind == 1:     # a scaled or sheared pose
        pose = np.asarray(camera["cam_to_world"], float)
        pose[:3, :3] *= 1.0 + float(rng.normal(0, 0.01))
        pose[0, 1] += float(rng.normal(0, 0.01))
        camera["cam_to_world"] = pose.tolist()
    elif kind == 2:     # wrong shapes and types
        camera[["K", "cam_to_world"][int(rng.integers(2))]] = [None, "x", [1, 2], {}, [[1] * 3] * 2, 7][
            int(rng.integers(6))]
    elif kind == 3:
        meta.pop("camera", None)
    elif kind == 4:
        return [b"[]", b"null", b"1e400", b'"x"', b"{" * 50, b"[" * 5000 + b"]" * 5000,
                b'{"camera": ' * 3000 + b"{}" + b"}" * 3000][int(rng.integers(7))]
    elif kind == 5:
        meta["camera"] = [1, 2, 3]
    elif kind == 6:
        camera["K"] = [[10 ** 400, 0, 1], [0, 1, 1], [0, 0, 1]]   # an int no float holds
        return json.dumps(meta).encode()
    else:
        return mutate_bytes(rng, data)
    return json.dumps(meta).encode()


def mutate_npz(rng, data: bytes) -> bytes:
    kind = int(rng.integers(3))
    if kind == 0:       # an npy header's shape, in place (same length: the zip stays parseable)
        matches = [m for m in re.finditer(rb"'shape': \((\d+), ?(\d*)\)", data)]
        if matches:
            match = matches[int(rng.integers(len(matches)))]
            digits = match.end(1) - match.start(1)
            value = str(int(rng.integers(0, 10 ** min(digits, 18)))).rjust(digits, "9" if rng.random() < 0.5 else "0")
            return data[:match.start(1)] + value.encode()[:digits] + data[match.end(1):]
    if kind == 1:       # a zip of arbitrary members
        import zipfile
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w") as archive:
            for i in range(int(rng.integers(0, 4))):
                name = ["surface_xyz.npy", "x.npy", "notes.txt", "a/b.npy"][int(rng.integers(4))]
                archive.writestr(f"{i}{name}" if rng.random() < 0.5 else name,
                                 rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8).tobytes())
        return buffer.getvalue()
    return mutate_bytes(rng, data)


def mutate_exr(rng, data: bytes) -> bytes:
    match = re.search(rb"dataWindow\0box2i\0\x10\0\0\0", data)
    if match is not None and rng.random() < 0.6:
        values = list(struct.unpack("<4i", data[match.end():match.end() + 16]))
        index = int(rng.integers(4))
        choice = int(rng.integers(3))
        if choice == 0:
            values[index] += int(rng.integers(-40, 41))
        elif choice == 1:
            values[index] ^= 1 << int(rng.integers(31))
        else:
            values[index] = int(rng.integers(-(1 << 31), 1 << 31))
        return data[:match.end()] + struct.pack("<4i", *values) + data[match.end() + 16:]
    return mutate_bytes(rng, data)


def mutate_member(rng, examples: dict) -> bytes:
    """One member of one example changed, re-packed into a valid tar by write_shard."""
    from dataprep.format.shards import write_shard
    key = sorted(examples)[int(rng.integers(len(examples)))]
    ext = ("json", "npz", "exr")[int(rng.integers(3))]
    changed = {k: dict(v) for k, v in examples.items()}
    mutator = {"json": mutate_json, "npz": mutate_npz, "exr": mutate_exr}[ext]
    changed[key][ext] = mutator(rng, changed[key][ext])
    if rng.random() < 0.1:
        del changed[key][("json", "npz", "exr")[int(rng.integers(3))]]
    with tempfile.TemporaryDirectory(dir=SCRATCH) as tmp:
        write_shard(Path(tmp) / SHARD, changed)
        return (Path(tmp) / SHARD).read_bytes()


KINDS = ("bytes", "bytes", "header", "pax", "member", "member", "member")


def mutation(rng, data: bytes, headers: list[int], examples: dict) -> tuple[str, bytes]:
    kind = KINDS[int(rng.integers(len(KINDS)))]
    if kind == "bytes":
        return kind, mutate_bytes(rng, data)
    if kind == "header":
        return kind, mutate_tar_header(rng, data, headers)
    if kind == "pax":
        return kind, splice_pax(rng, data, headers)
    return kind, mutate_member(rng, examples)


# ------------------------------------------------------------------------------------ one run

def fuzz(dataset: Path, count: int, seed: int) -> dict:
    """Mutate ``dataset``'s shard ``count`` times; the summary of what escaped or went wrong."""
    import torch

    from dataprep.format.shards import iter_members
    from dataprep.checks.verify import verify_dataset
    from model.data import CorruptExampleError, ResolutionError, ShardDataset

    original = (dataset / SHARD).read_bytes()
    examples = dict(iter_members(dataset / SHARD))
    with tarfile.open(dataset / SHARD) as tar:
        headers = [m.offset for m in tar.getmembers()]
    rng = np.random.default_rng(seed)
    summary = {"mutations": 0, "unchanged": 0, "escapes": 0, "bad_messages": 0, "undetected": 0, "nan_yielded": 0,
               "memory": 0, "verify_problems": 0, "loader_refusals": 0, "loader_examples": 0, "kinds": {},
               "failures": []}
    with tempfile.TemporaryDirectory(dir=SCRATCH) as tmp:
        folder = Path(tmp) / "dataset"
        folder.mkdir()
        for index in range(count):
            kind, data = mutation(rng, original, headers, examples)
            summary["mutations"] += 1
            summary["kinds"][kind] = summary["kinds"].get(kind, 0) + 1
            summary["unchanged"] += data == original
            with_manifest = index % 2 == 0
            (folder / SHARD).write_bytes(data)
            if with_manifest:
                shutil.copy(dataset / "manifest.json", folder / "manifest.json")
            else:
                (folder / "manifest.json").unlink(missing_ok=True)

            def fail(what: str, detail: str) -> None:
                summary[what] += 1
                if len(summary["failures"]) < 20:
                    summary["failures"].append({"index": index, "kind": kind, "what": what, "detail": detail[-1500:]})

            try:
                report = verify_dataset(folder)
            except Exception:  # noqa: BLE001 - what the fuzzer counts
                fail("escapes", "verify: " + traceback.format_exc())
            else:
                summary["verify_problems"] += len(report.problems)
                for problem in report.problems:
                    if not problem.startswith((f"{SHARD}: ", "manifest.json: ")):
                        fail("bad_messages", problem)
                    if "MemoryError" in problem:
                        fail("memory", problem)
                if with_manifest and data != original and report.ok:
                    fail("undetected", "verify found nothing wrong with a changed shard")
            skip = index % 4 < 2
            try:
                dataset_ = ShardDataset(folder / SHARD, resolution=32, depth_scale_m=0.25, surface_points=64,
                                        near_points=64, skip_corrupt=skip)
                for example in dataset_:
                    summary["loader_examples"] += 1
                    bad = [k for k, v in example.items() if isinstance(v, torch.Tensor) and v.is_floating_point()
                           and not torch.isfinite(v).all()]
                    if bad:
                        fail("nan_yielded", f"{example['key']}: {bad}")
                summary["loader_refusals"] += dataset_.skipped
            except (CorruptExampleError, ResolutionError) as error:
                if skip and isinstance(error, CorruptExampleError):
                    fail("escapes", f"loader (skip_corrupt): {error}")
                summary["loader_refusals"] += 1
                if SHARD not in str(error):
                    fail("bad_messages", f"loader: {error}")
            except MemoryError:
                fail("memory", "loader: " + traceback.format_exc())
            except Exception:  # noqa: BLE001 - what the fuzzer counts
                fail("escapes", "loader: " + traceback.format_exc())
    return summary


def _cap() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (CAP, CAP))


def run_capped(dataset: Path, count: int, seed: int) -> dict:
    done = subprocess.run([sys.executable, str(Path(__file__).resolve()), str(dataset), "--count", str(count),
                           "--seed", str(seed)], cwd=ROOT, preexec_fn=_cap, capture_output=True, text=True,
                          timeout=max(600, count // 10))
    assert done.returncode == 0, f"fuzz child exited {done.returncode}:\n{done.stderr[-4000:]}"
    return json.loads(done.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------ pytest

def test_fuzzed_shards_never_escape(tmp_path, capsys):
    from conftest import synth_person_shards

    job = tomllib.loads((ROOT / "render_jobs" / "ci_tiny.toml").read_text())
    dataset = synth_person_shards(tmp_path, job)
    start = time.perf_counter()
    summary = run_capped(dataset, MUTATIONS, SEED)
    seconds = time.perf_counter() - start
    with capsys.disabled():
        print(f"\nshard fuzz: {summary['mutations']} mutations (seed {SEED}, {seconds:.0f} s), "
              f"{summary['escapes']} escapes, {summary['bad_messages']} unnamed problems, {summary['memory']} "
              f"MemoryErrors, {summary['nan_yielded']} non-finite examples yielded, {summary['undetected']} "
              f"undetected; kinds {summary['kinds']}")
    assert summary["mutations"] == MUTATIONS
    for what in ("escapes", "bad_messages", "memory", "nan_yielded", "undetected"):
        assert summary[what] == 0, json.dumps(summary["failures"], indent=1)
    # The mutations reach the readers' refusals and leave some examples readable: a fuzzer that
    # only ever broke the tar at byte 0 (or never changed anything) would not pass this.
    assert summary["unchanged"] < MUTATIONS // 20
    assert summary["loader_refusals"] > MUTATIONS // 4 and summary["loader_examples"] > MUTATIONS // 4
    assert all(summary["kinds"].get(kind, 0) > MUTATIONS // 20 for kind in set(KINDS))


def main() -> None:
    parser = argparse.ArgumentParser(description="Fuzz verify and the model's loader with mutated shards.")
    parser.add_argument("dataset", type=Path, help=f"a rendered dataset folder with {SHARD} and manifest.json")
    parser.add_argument("--count", type=int, default=MUTATIONS)
    parser.add_argument("--seed", type=int, default=SEED)
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    logging_off()
    print(json.dumps(fuzz(args.dataset, args.count, args.seed)))


def logging_off() -> None:
    """The loader logs a warning per skipped example; thousands of them are noise here."""
    import logging
    logging.getLogger("model.data").setLevel(logging.ERROR)


if __name__ == "__main__":
    main()
