"""The fault-injection job (issues 15 and 23): messy and hostile inputs, SIGKILL, SIGINT and SIGTERM
mid-job, a changed scan, a second render on the same folder, a full disk, resume.

    .venv/bin/python -m experiments.fault_injection --size full --out out/faults    # ~40 min on 2 cores
    .venv/bin/python -m experiments.fault_injection --size test --out /tmp/faults   # ~5-9 min (tests/experiments/test_fault_injection.py)
    .venv/bin/python -m experiments.fault_injection --tables out/faults/results.json  # the tables of docs/reliability.md

Main job. Inputs: N synthetic people (dataprep.synth.procedural, seed = index) and M procedural skies, with
some of each replaced, at seeded random positions, by bad inputs of every kind the loaders refuse
or skip (experiments.bad_inputs: issue 15's malformed files, and issue 23's files outside the scan
folder and a GLB whose accessor declares 1e9 vertices; at least one of each kind, else about 5%),
plus two good scans whose names no USTAR header holds (120 ASCII characters, 46 x "ü") and a
1,200-level folder tree under both --scans and --hdri. The job is ci_tiny (32 px, 2 views per
scan, one scan per shard, hdri = "cycle") run by the real command line (`dataprep render
--workers 2`) in its own process group, as a terminal or a scheduler starts it. It is stopped at
K + I moments (each after a seeded random number of finished shards, plus a random fraction of a
second, so it lands inside a shard), K times by SIGKILL and I times by SIGINT or SIGTERM sent to
the process group (Ctrl-C, a scheduler's stop), and resumed each time. Once, between two runs, a
good scan whose shard is finished is re-downloaded with other content: the resume must refuse it
(exit 2, naming the file and the shard), and every later run passes `--rerender-changed` (and may
be stopped too). Finally an uninterrupted run of the same final inputs into another folder is
the reference: every shard, the re-rendered one included, must be byte-identical to it. While
the reference renders, a second identical `dataprep render` on its folder must be refused (exit 2,
naming the first one's pid) without touching anything.

Full disk (as root): the same command into a tmpfs of 40% of the reference's size must stop at
once with one line naming the path; the tmpfs is remounted larger and the resume must end with
every shard byte-identical to the reference. Skipped, with the reason, where no tmpfs can be
mounted.

Memory: a scan whose 12000² PNG needs more than `--worker-memory 1` (GiB) among good scans (the
budget refuses it, or the limit behind it does), and a valid 16384x8192 HDRI (0.84 MB on disk,
1.6 GB decoded) beside a small one under the default budget (it must be used), each a small job
of its own, re-run once (nothing new may be rendered).

Figures (results.json, and the tables of docs/reliability.md): examples expected vs present,
bad inputs injected vs reported (each by name, as a failure or a skip with the expected reason),
good examples lost (must be 0), shards byte-identical to the uninterrupted run, resume overhead,
wall times; and per kind of fault: injected, reported by name, good examples lost, resume
converged, the workers' peak RSS (records' ``worker_peak_rss_bytes``) and the main process's.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from dataprep.synth.procedural import write_synth_hdri, write_synth_person
from dataprep.checks.verify import verify_dataset
from experiments.bad_inputs import (DEEP_HDRI_TREE, DEEP_SCAN_TREE, HDRI_FAULTS, HOSTILE_SCAN_FAULTS, LONG_NAMES,
                                    ROOT_FAULTS, SCAN_FAULTS, remove_deep_tree, write_bad_hdri, write_bad_scan,
                                    write_deep_tree, write_hostile_scan, write_huge_hdri, write_huge_texture_scan,
                                    write_root_junk)

ROOT = Path(__file__).resolve().parents[1]
JOB = ROOT / "render_jobs" / "ci_tiny.toml"
# The huge HDRI is 8192x4096 at test size (16384x8192 took ~2 min of the test's budget, docs/reliability.md).
SIZES = {"test": {"scans": 40, "hdris": 10, "kills": 3, "interrupts": 2, "memory_scans": 2,
                  "texture_side": 12000, "hdri_width": 8192},
         "full": {"scans": 1000, "hdris": 100, "kills": 4, "interrupts": 4, "memory_scans": 4,
                  "texture_side": 12000, "hdri_width": 16384}}
BAD_FRACTION = 0.05
INPUTS_VERSION = 2               # done.json's layout; inputs written by another version are rewritten
DEEP_LEVELS = 1200
TEXTURE_BUDGET_GIB = "1"         # --worker-memory of the huge-texture job
DISK_FRACTION = 0.4              # the small tmpfs holds this fraction of the reference dataset
TIMEOUT = 3600                   # seconds any one command may take before the job calls it hung
INTERRUPT_SIGNALS = ("SIGINT", "SIGTERM")


# ------------------------------------------------------------------------------------- inputs

def make_inputs(root: Path, scans: int, hdris: int, seed: int) -> dict:
    """Write the main job's inputs; returns {"good_scans", "good_hdris", "long_names": {fault: name},
    "bad": [{"input", "name", "fault", "outcome", "words"}]} (the deep trees: `_deep_trees`)."""
    rng = np.random.default_rng(seed)
    scan_kinds, hdri_kinds = [*SCAN_FAULTS, *HOSTILE_SCAN_FAULTS], list(HDRI_FAULTS)
    bad_scans = max(len(scan_kinds), round(BAD_FRACTION * scans))
    bad_hdris = max(len(hdri_kinds), round(BAD_FRACTION * hdris))
    scan_slots = set(rng.choice(scans, size=bad_scans, replace=False).tolist())
    hdri_slots = set(rng.choice(hdris, size=bad_hdris, replace=False).tolist())
    bad, good_scans, good_hdris = [], [], []

    def entry(kind, name, fault, expectation):
        outcome, words = expectation
        bad.append({"input": kind, "name": name, "fault": fault, "outcome": outcome,
                    "words": list(words) if isinstance(words, tuple) else words})

    for i, slot in enumerate(sorted(scan_slots)):
        kind, name = scan_kinds[i % len(scan_kinds)], f"scan_{slot:05d}"
        writer = write_bad_scan if kind in SCAN_FAULTS else write_hostile_scan
        entry("scan", name, kind, writer(root / "scans", name, kind))
    for i in range(scans):
        if i not in scan_slots:
            write_synth_person(root / "scans" / f"scan_{i:05d}", seed=i)
            good_scans.append(f"scan_{i:05d}")
    for k, name in enumerate(LONG_NAMES.values()):
        write_synth_person(root / "scans" / name, seed=20_000 + k)
        good_scans.append(name)
    for name in ROOT_FAULTS:
        entry("scan", name, name, write_root_junk(root / "scans", name))
    for i, slot in enumerate(sorted(hdri_slots)):
        kind = hdri_kinds[i % len(hdri_kinds)]
        entry("hdri", f"sky_{slot:04d}.exr", kind, write_bad_hdri(root / "hdri" / f"sky_{slot:04d}.exr", kind))
    for i in range(hdris):
        if i not in hdri_slots:
            write_synth_hdri(root / "hdri" / f"sky_{i:04d}.exr", width=64, seed=i)
            good_hdris.append(f"sky_{i:04d}")
    entry("scan", DEEP_SCAN_TREE[0], "deep_scan_tree", DEEP_SCAN_TREE[1])
    entry("hdri", DEEP_HDRI_TREE[0], "deep_hdri_tree", DEEP_HDRI_TREE[1])
    return {"good_scans": good_scans, "good_hdris": good_hdris, "long_names": dict(LONG_NAMES), "bad": bad}


def _deep_trees(inputs: Path) -> list[Path]:
    """(Re)make the 1,200-level trees (removed at the end of every run: shutil.rmtree cannot)."""
    trees = [inputs / "scans" / DEEP_SCAN_TREE[0], inputs / "hdri" / DEEP_HDRI_TREE[0]]
    for tree, leaf in zip(trees, ("body.obj", "deep.exr")):
        if not tree.exists():
            write_deep_tree(tree, DEEP_LEVELS, leaf)
    return trees


def make_memory_inputs(root: Path, config: dict) -> dict:
    """The memory jobs' inputs: good scans beside the huge-texture scan (its own job under a small
    --worker-memory), and good scans under a huge HDRI beside a small one (the default budget)."""
    made = {}
    for i in range(config["memory_scans"]):
        write_synth_person(root / "texture" / "scans" / f"person_{i}", seed=30_000 + i)
        write_synth_person(root / "big_hdri" / "scans" / f"person_{i}", seed=31_000 + i)
    made["texture"] = {"good_scans": [f"person_{i}" for i in range(config["memory_scans"])],
                       "bad": [{"input": "scan", "name": "huge_texture", "fault": "huge_texture",
                                **_expectation(write_huge_texture_scan(root / "texture" / "scans" / "huge_texture",
                                                                       config["texture_side"]))}]}
    write_synth_hdri(root / "texture" / "hdri" / "sky.exr", width=64, seed=1)
    write_synth_hdri(root / "big_hdri" / "hdri" / "sky.exr", width=64, seed=2)
    made["big_hdri"] = {"good_scans": [f"person_{i}" for i in range(config["memory_scans"])],
                        "bad": [{"input": "hdri", "name": "huge.exr", "fault": "huge_hdri",
                                 **_expectation(write_huge_hdri(root / "big_hdri" / "hdri" / "huge.exr",
                                                                config["hdri_width"]))}]}
    return made


def _expectation(pair) -> dict:
    outcome, words = pair
    return {"outcome": outcome, "words": list(words) if isinstance(words, tuple) else words}


# ------------------------------------------------------------------------------ running a job

class _Job:
    """One `dataprep render` in its own process group (as a terminal or a scheduler starts it),
    with its output and two peaks: the main process's (its VmHWM, sampled every 50 ms) and the
    largest of its processes' (wait4's ru_maxrss: the main one and the workers it reaped)."""

    def __init__(self, command: list[str]):
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                        start_new_session=True)
        self.pid, self.code, self.largest_rss, self.main_rss = self.process.pid, None, None, 0
        self.started = time.perf_counter()
        self.seconds = None
        self._text = {}
        self._threads = [threading.Thread(target=self._read, args=(stream, key), daemon=True)
                         for stream, key in ((self.process.stdout, "out"), (self.process.stderr, "err"))]
        self._threads.append(threading.Thread(target=self._sample, daemon=True))
        for thread in self._threads:
            thread.start()

    def _read(self, stream, key: str) -> None:
        self._text[key] = stream.read()

    def _sample(self) -> None:
        while self.code is None:
            try:
                found = re.search(r"VmHWM:\s+(\d+) kB", Path(f"/proc/{self.pid}/status").read_text())
            except OSError:
                return
            if found is None:              # a zombie: no memory left to measure
                return
            self.main_rss = max(self.main_rss, int(found.group(1)) * 1024)
            time.sleep(0.05)

    def poll(self) -> int | None:
        if self.code is None:
            pid, status, usage = os.wait4(self.pid, os.WNOHANG)
            if pid:
                self.code = self.process.returncode = os.waitstatus_to_exitcode(status)
                self.largest_rss = usage.ru_maxrss * 1024      # Linux: KiB
                self.seconds = time.perf_counter() - self.started
        return self.code

    def wait(self, timeout: float = TIMEOUT) -> int:
        deadline = time.perf_counter() + timeout
        while self.poll() is None:
            if time.perf_counter() > deadline:
                os.killpg(self.pid, signal.SIGKILL)
                self.wait()
                raise TimeoutError(f"{' '.join(self.process.args)} ran past {timeout} s")
            time.sleep(0.02)
        return self.code

    def send(self, signum: int) -> None:
        os.killpg(self.pid, signum)

    def result(self, timeout: float = TIMEOUT) -> tuple[int, dict | None, str]:
        self.wait(timeout)
        for thread in self._threads:
            thread.join()
        try:
            summary = json.loads(self._text.get("out") or "")
        except ValueError:
            summary = None
        return self.code, summary, self._text.get("err") or ""


def _command(scans: Path, hdri: Path, out: Path, *extra: str) -> list[str]:
    return [str(Path(sys.executable).parent / "dataprep"), "render", "--scans", str(scans), "--hdri", str(hdri),
            "--job", str(JOB), "--out", str(out), "--workers", "2", "--no-progress", *extra]


def _render(scans: Path, hdri: Path, out: Path, *extra: str) -> _Job:
    return _Job(_command(scans, hdri, out, *extra))


def _finished(out: Path) -> int:
    return len(list((out / "records").glob("shard-*.json"))) if (out / "records").is_dir() else 0


def _records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "records").glob("shard-*.json"))] \
        if (out / "records").is_dir() else []


def _lines(stderr: str) -> list[str]:
    """What the command line itself said on stderr (its lines start "dataprep: "); native libraries
    print their own lines (OpenEXR's C library names a truncated file it is asked to read)."""
    return [line for line in stderr.splitlines() if line.startswith("dataprep: ")]


def _other_lines(stderr: str) -> int:
    return sum(1 for line in stderr.splitlines() if line.strip() and not line.startswith("dataprep: "))


def _stop_after(job: _Job, out: Path, shards: int, delay: float, signum: int) -> float | None:
    """Send `signum` to the job's process group once `shards` records exist, `delay` seconds later;
    returns the seconds from the signal to the job's exit, None if the job ended first."""
    while _finished(out) < shards:
        if job.poll() is not None:
            return None
        time.sleep(0.05)
    time.sleep(delay)
    if job.poll() is not None:
        return None
    sent = time.perf_counter()
    job.send(signum)
    try:
        job.wait(timeout=120)
    except TimeoutError:
        return float("inf")
    return time.perf_counter() - sent


def _shard_digests(out: Path) -> dict[str, str]:
    from dataprep.format.shards import file_sha256
    return {p.name: file_sha256(p) for p in sorted(out.glob("shard-*.tar"))}


def _words_ok(words, text: str) -> bool:
    """`words` (None, a string, or a list of alternatives) in `text`."""
    if words is None:
        return True
    return any(w in text for w in ([words] if isinstance(words, str) else words))


def _reported(out: Path) -> tuple[dict, dict]:
    """The manifest and {(input, name or path): (outcome, "path: reason" as the CLI prints it)}."""
    manifest = json.loads((out / "manifest.json").read_text())
    reported = {}
    for failure in manifest["failures"]:
        key = ("hdri", Path(failure["path"]).name) if failure.get("hdri") else ("scan", failure["scan_id"])
        reported[key] = ("failed", f"{failure['path']}: {failure['reason']}")
    for skip in manifest["inputs"]["skipped"]:
        reported[(skip["kind"], skip["path"])] = ("skipped", skip["reason"])
    return manifest, reported


def _match(bad: dict, reported: dict) -> tuple | None:
    """The reported key of a bad entry: its name, or a path inside it (a deep tree's skipped folder)."""
    for key in reported:
        if key[0] == bad["input"] and (key[1] == bad["name"] or key[1].startswith(bad["name"] + "/")):
            return key
    return None


def _account(bad: list[dict], reported: dict) -> tuple[list[dict], list[str]]:
    """Each bad entry with "reported_correctly"; and the reported keys no bad entry explains."""
    matched, checked = set(), []
    for entry in bad:
        key = _match(entry, reported)
        ok = key is not None and reported[key][0] == entry["outcome"] and _words_ok(entry["words"], reported[key][1])
        if key is not None:
            matched.add(key)
        checked.append({**entry, "reported_correctly": ok,
                        "reported_as": list(reported[key]) if key is not None else None})
    return checked, sorted(f"{k}:{n}" for k, n in set(reported) - matched)


def _peak(records: list[dict], keep=lambda record: True) -> int | None:
    values = [r["worker_peak_rss_bytes"] for r in records if keep(r) and r.get("worker_peak_rss_bytes")]
    return max(values) if values else None


# ----------------------------------------------------------------------------- the main job

def _events(config: dict) -> list[str]:
    """SIGKILL first (the changed-scan step follows the first stop), interruptions in between."""
    events = []
    for j in range(max(config["kills"], config["interrupts"])):
        if j < config["kills"]:
            events.append("SIGKILL")
        if j < config["interrupts"]:
            events.append(INTERRUPT_SIGNALS[j % 2])
    return events


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    found = {}
    for base in (folder, folder / "records"):
        if base.is_dir():
            for entry in os.scandir(base):
                if entry.is_file(follow_symlinks=False):
                    status = entry.stat(follow_symlinks=False)
                    found[str(Path(entry.path).relative_to(folder))] = (status.st_size, status.st_mtime_ns)
    return found


# What the first (holding) render writes while it renders: its shards, its records, their temporary files.
OWN_WRITES = re.compile(r"(records/)?\.?shard-\d+\.(tar|json)(\.(\d+)\.partial)?")


def _second_render(first: _Job, scans: Path, hdri: Path, out: Path) -> dict:
    """A second identical render on `out` while `first` renders it: refused, touching nothing."""
    deadline = time.perf_counter() + TIMEOUT
    while _finished(out) < 1 and first.poll() is None and time.perf_counter() < deadline:
        time.sleep(0.05)
    lock = out / ".dataprep.jobs.lock"
    before, lock_before = _snapshot(out), lock.read_bytes() if lock.is_file() else None
    second = _render(scans, hdri, out)
    code, _, stderr = second.result()
    after, lock_after = _snapshot(out), lock.read_bytes() if lock.is_file() else None
    still_running = first.poll() is None
    changed = sorted(n for n in set(before) | set(after) if before.get(n) != after.get(n))
    foreign = [n for n in changed if not (m := OWN_WRITES.fullmatch(n)) or m.group(4) == str(second.pid)]
    lines = _lines(stderr)
    return {"first_pid": first.pid, "second_exit_code": code, "second_seconds": round(second.seconds, 2),
            "message": lines[0] if lines else "", "one_line": len(lines) == 1, "traceback": "Traceback" in stderr,
            "other_stderr_lines": _other_lines(stderr), "names_pid": f"pid {first.pid}" in stderr and "being rendered" in stderr,
            "first_still_running": still_running, "files_changed_by_the_first": len(changed) - len(foreign),
            "files_touched_by_the_second": foreign,
            "lock_unchanged": lock_after is not None and lock_before == lock_after}


def _disk_usage(folder: Path) -> int:
    """Bytes the files under `folder` take in 4 KiB pages (what a tmpfs charges)."""
    total = 0
    for base, _, files in os.walk(folder):
        total += sum(-(-os.path.getsize(os.path.join(base, f)) // 4096) * 4096 for f in files)
    return total


def _full_disk(scans: Path, hdri: Path, work: Path, reference: Path, reference_digests: dict,
               reference_seconds: float, total_shards: int) -> dict:
    """Render into a tmpfs that holds DISK_FRACTION of the dataset, remount it larger, resume."""
    if os.geteuid() != 0:
        return {"skipped": "needs root to mount a small tmpfs (mount -t tmpfs); run the job as root"}
    need = _disk_usage(reference)
    size_k = max(64, int(DISK_FRACTION * need / 1024))
    disk = work / "disk"
    disk.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_k}k", "tmpfs", str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        return {"skipped": f"mount -t tmpfs failed: {mounted.stderr.strip() or mounted.returncode}"}
    try:
        out = disk / "out"
        stopped = _render(scans, hdri, out)
        code, _, stderr = stopped.result()
        lines = _lines(stderr)
        kept = _records(out)
        kept_digests = _shard_digests(out)
        kept_identical = all(kept_digests.get(r["shard"]) == reference_digests.get(r["shard"]) for r in kept)
        larger = -(-4 * need // 1024) + 1024
        subprocess.run(["mount", "-o", f"remount,size={larger}k", str(disk)], check=True, capture_output=True)
        resumed = _render(scans, hdri, out)
        resume_code, resume_summary, _ = resumed.result()
        digests = _shard_digests(out)
        manifest, _ = _reported(out) if (out / "manifest.json").is_file() else ({"shards": []}, {})
        present = {key for shard in manifest["shards"] for key in shard["examples"]}
        reference_present = {key for shard in json.loads((reference / "manifest.json").read_text())["shards"]
                             for key in shard["examples"]}
        line = lines[0] if lines else ""
        return {"tmpfs_kib": size_k, "dataset_kib": need // 1024, "exit_code": code, "message": line,
                "one_line": len(lines) == 1, "traceback": "Traceback" in stderr,
                "other_stderr_lines": _other_lines(stderr), "names_path": "No space left on device" in line and str(out) in line,
                "says_resume": "re-run the same command to resume" in line,
                "shards_kept": len(kept), "shards": total_shards, "kept_identical_to_reference": kept_identical,
                "stopped_seconds": round(stopped.seconds, 1),
                "stopped_fraction_of_reference_time": round(stopped.seconds / reference_seconds, 2),
                "remounted_kib": larger, "resume_exit_code": resume_code,
                "resume_rendered_shards": resume_summary["rendered_shards"] if resume_summary else None,
                "resume_seconds": round(resumed.seconds, 1),
                "partials_left": sorted(p.name for p in out.glob(".*.partial")),
                "examples_lost": len(reference_present - present),
                "identical_to_reference": digests == reference_digests,
                "verify_problems": len(verify_dataset(out).problems),
                "worker_peak_rss_bytes": _peak(_records(out)),
                "main_peak_rss_bytes": max(stopped.main_rss, resumed.main_rss)}
    finally:
        for _ in range(20):
            if subprocess.run(["umount", str(disk)], capture_output=True).returncode == 0:
                break
            time.sleep(0.25)


def _memory_job(name: str, scans: Path, hdri: Path, out: Path, made: dict, extra: tuple[str, ...] = ()) -> dict:
    """A small job of good scans beside one memory-hungry input, and its re-run."""
    job = _render(scans, hdri, out, *extra)
    code, summary, stderr = job.result()
    result = {"job": name, "extra_arguments": list(extra), "exit_code": code, "seconds": round(job.seconds, 1),
              "main_peak_rss_bytes": job.main_rss, "largest_process_peak_rss_bytes": job.largest_rss,
              "stderr_tail": stderr.strip().splitlines()[-3:] if code not in (0, 1) else []}
    if not (out / "manifest.json").is_file():
        return {**result, "manifest": False, "bad": made["bad"], "good_examples_lost": None, "converged": False}
    manifest, reported = _reported(out)
    bad, unexplained = _account(made["bad"], reported)
    expected = {f"{s}_v{k:03d}" for s in made["good_scans"] for k in range(2)}
    present = {key for shard in manifest["shards"] for key in shard["examples"]}
    records = _records(out)
    again = _render(scans, hdri, out, *extra)
    again_code, again_summary, _ = again.result()
    after, _ = _reported(out)
    for entry in bad:
        if entry["outcome"] == "usable":
            # Used (in the plan, drawn by shards, refused by none), or refused by name with the
            # writer's words (the budget's estimate): both are a right answer, losing scans is not.
            hid = Path(entry["name"]).stem.replace(".", "_")
            entry["shards_drawing_it"] = sum(hid in r.get("hdris", {}) for r in records)
            entry["used"] = (hid in manifest["inputs"]["hdris"] and entry["shards_drawing_it"] > 0
                             and entry["reported_as"] is None)
            entry["refused_by_name"] = (entry["reported_as"] is not None and entry["reported_as"][0] == "failed"
                                        and _words_ok(entry["words"], entry["reported_as"][1]))
            entry["reported_correctly"] = entry["used"] or entry["refused_by_name"]
            entry["worker_peak_rss_bytes"] = _peak(records, lambda r: hid in r.get("hdris", {}))
        else:
            entry["worker_peak_rss_bytes"] = _peak(records, lambda r: entry["name"] in r.get("inputs", {}))
    return {**result, "manifest": True, "bad": bad, "reported_but_not_injected": unexplained,
            "examples_expected": len(expected), "examples_present": len(present & expected),
            "good_examples_lost": len(expected - present), "unexpected_examples": len(present - expected),
            "worker_peak_rss_bytes": _peak(records),
            "rerun_exit_code": again_code, "rerun_rendered_shards": again_summary["rendered_shards"] if again_summary else None,
            "converged": bool(again_summary) and again_summary["rendered_shards"] == 0 and again_code == code
                         and after == manifest,
            "verify_problems": len(verify_dataset(out).problems)}


def run(out: Path, size: str = "test", seed: int = 0, log=print) -> dict:
    config = SIZES[size]
    out = Path(out)
    inputs = out / "inputs"
    start = time.perf_counter()
    done = inputs / "done.json"
    if not done.is_file() or json.loads(done.read_text()).get("version") != INPUTS_VERSION \
            or json.loads(done.read_text()).get("config") != {**config, "seed": seed}:
        if inputs.exists():
            subprocess.run(["rm", "-rf", "--", str(inputs)], check=True)   # deep trees: not shutil.rmtree
        made = make_inputs(inputs, config["scans"], config["hdris"], seed)
        made["memory"] = make_memory_inputs(inputs / "memory", config)
        done.write_text(json.dumps({"version": INPUTS_VERSION, "config": {**config, "seed": seed}, **made}))
    made = json.loads(done.read_text())
    trees = _deep_trees(inputs)
    try:
        result = _run(out, inputs, made, config, size, seed, time.perf_counter() - start, log)
    finally:
        for tree in trees:
            remove_deep_tree(tree)
    return result


def _run(out: Path, inputs: Path, made: dict, config: dict, size: str, seed: int, inputs_seconds: float, log) -> dict:
    bad = made["bad"]
    failed_names = {b["name"] for b in bad if b["input"] == "scan" and b["outcome"] == "failed"}
    scans, hdri, data = inputs / "scans", inputs / "hdri", out / "interrupted"
    total_shards = len(made["good_scans"]) + len(failed_names)
    rng = np.random.default_rng(seed + 1)
    events = _events(config)
    # One stop in each of K + I equal stretches of the job, so that every stop lands in its own run;
    # an interruption leaves a few shards to go, so that it lands while shards render.
    edges = np.linspace(1, total_shards, len(events) + 1).astype(int)
    targets = [int(rng.integers(low, max(low + 1, high))) for low, high in zip(edges[:-1], edges[1:])]
    targets = [t if e == "SIGKILL" else min(t, total_shards - 6) for t, e in zip(targets, events)]
    # A stop may land a shard or two late: the next one waits for at least 3 more shards.
    for k in range(1, len(targets)):
        targets[k] = min(max(targets[k], targets[k - 1] + 3), total_shards - 1)
    log(f"{len(made['good_scans'])} good scans, {len(made['good_hdris'])} good HDRIs, {len(bad)} bad inputs; "
        f"{total_shards} shards; {', '.join(f'{e} after {t}' for e, t in zip(events, targets))} finished shards")

    stops, refusal, flag, completed = [], None, [], []
    run_start = time.perf_counter()
    for k, (name, target) in enumerate(zip(events, targets)):
        signum = getattr(signal, name)
        delay = float(rng.uniform(0.0, 0.6 if name == "SIGKILL" else 0.3))
        stop = {"signal": name, "after_shards": target, "landed": False}
        if _finished(data) < target:
            job = _render(scans, hdri, data, *flag)
            seconds = _stop_after(job, data, target, delay, signum)
            code, summary, stderr = job.result()
            stop.update(landed=seconds is not None, finished_then=_finished(data), exit_code=code)
            if seconds is None:
                completed.append((code, summary, stderr))
            elif name != "SIGKILL":
                lines = _lines(stderr)
                stop.update(seconds_to_exit=round(seconds, 2), message=lines[0] if lines else "",
                            one_line=len(lines) == 1, traceback="Traceback" in stderr,
                            other_stderr_lines=_other_lines(stderr),
                            message_ok=len(lines) == 1 and f"interrupted by {name}" in lines[0]
                            and "re-run the same command to resume" in lines[0])
            # An interruption (or a kill) is never recorded as an example's failure.
            stop["failures_not_injected"] = sorted({f["scan_id"] for r in _records(data) for f in r["failures"]
                                                    if f["scan_id"] not in failed_names})
            log(f"stop {k + 1}: {name} {'landed' if stop['landed'] else 'not sent (the job ended first)'}, "
                f"exit {code}, {stop['finished_then']} shards finished")
        else:
            stop["finished_then"] = _finished(data)
            log(f"stop {k + 1}: not needed, {_finished(data)} shards already finished")
        stops.append(stop)
        if k == 0:
            # Between two runs, a finished good scan is re-downloaded under the same name: the next
            # run must refuse it; every later run passes --rerender-changed (and may be stopped too).
            finished = _records(data)
            candidates = sorted(s for r in finished for s in r["inputs"] if s in made["good_scans"])
            changed_scan = candidates[len(candidates) // 2]
            shard = next(r["shard"] for r in finished if changed_scan in r["inputs"])
            write_synth_person(scans / changed_scan, seed=10_000 + seed)
            code, _, stderr = _render(scans, hdri, data).result()
            refusal = {"scan": changed_scan, "shard": shard, "exit_code": code,
                       "names_file_and_shard": f"{changed_scan}/" in stderr and shard in stderr,
                       "message": stderr.strip().splitlines()[0] if stderr.strip() else "",
                       "shards_unchanged_by_the_refused_run": _finished(data) == len(finished)}
            log(f"changed {changed_scan} (in {shard}): resume exit {code}, names file and shard: "
                f"{refusal['names_file_and_shard']}")
            flag = ["--rerender-changed"]
    final = _render(scans, hdri, data, *flag)
    code, summary, _ = final.result()
    completed.append((code, summary, ""))
    refusal["rerendered_by_completed_runs"] = sorted({n for _, summ, _ in completed if summ
                                                      for n in summ["rerendered_shards"]})
    interrupted_seconds = time.perf_counter() - run_start
    resume = _render(scans, hdri, data)
    resume_code, resume_summary, _ = resume.result()
    log(f"final run exit {code}; a resume with nothing to do: {resume.seconds:.1f} s "
        f"({resume_summary['skipped_shards'] if resume_summary else '?'} shards skipped)")

    reference_dir = out / "uninterrupted"
    reference = _render(scans, hdri, reference_dir)
    concurrent = _second_render(reference, scans, hdri, reference_dir)
    reference_code, _, _ = reference.result()
    log(f"uninterrupted run exit {reference_code} in {reference.seconds:.1f} s; a second render on its folder: "
        f"exit {concurrent['second_exit_code']}: {concurrent['message']}")

    manifest, reported = _reported(data)
    checked, unexplained = _account(bad, reported)
    expected_keys = {f"{s}_v{k:03d}" for s in made["good_scans"] for k in range(2)}
    present = {key for shard in manifest["shards"] for key in shard["examples"]}
    digests, reference_digests = _shard_digests(data), _shard_digests(reference_dir)
    records = _records(data)
    verify_problems = len(verify_dataset(data).problems)
    converged = (digests == reference_digests and bool(resume_summary) and resume_summary["rendered_shards"] == 0
                 and verify_problems == 0)
    main_peak = max(final.main_rss, resume.main_rss, reference.main_rss)
    for entry in checked:
        entry["worker_peak_rss_bytes"] = (_peak(records, lambda r: entry["name"] in r["inputs"])
                                          if entry["input"] == "scan" else None)
    long_names = {fault: {"name": name, "examples_present": len({f"{name}_v{k:03d}" for k in range(2)} & present),
                          "worker_peak_rss_bytes": _peak(records, lambda r: name in r["inputs"])}
                  for fault, name in made["long_names"].items()}
    disk = _full_disk(scans, hdri, out, reference_dir, reference_digests, reference.seconds, total_shards)
    log(f"full disk: {disk.get('skipped') or disk['message']}")
    memory_inputs = inputs / "memory"
    memory = {
        "huge_texture": _memory_job("huge_texture", memory_inputs / "texture" / "scans", memory_inputs / "texture" / "hdri",
                                    out / "memory_texture", made["memory"]["texture"],
                                    ("--worker-memory", TEXTURE_BUDGET_GIB)),
        "huge_hdri": _memory_job("huge_hdri", memory_inputs / "big_hdri" / "scans", memory_inputs / "big_hdri" / "hdri",
                                 out / "memory_hdri", made["memory"]["big_hdri"])}
    for name, side in memory.items():
        log(f"memory job {name}: exit {side['exit_code']}, {side.get('examples_present')} of "
            f"{side.get('examples_expected')} good examples, bad: "
            + "; ".join(f"{b['name']} {'ok' if b.get('reported_correctly') else 'NOT as expected'} "
                        f"({b.get('reported_as')})" for b in side["bad"]))

    kills = [s for s in stops if s["signal"] == "SIGKILL"]
    result = {
        "size": size, "seed": seed, "scans": config["scans"], "hdris": config["hdris"], "config": config,
        "good_scans": len(made["good_scans"]), "good_hdris": len(made["good_hdris"]),
        "examples_expected": len(expected_keys), "examples_present": len(present & expected_keys),
        "good_examples_lost": len(expected_keys - present), "unexpected_examples": len(present - expected_keys),
        "bad_injected": len(bad), "bad_reported_correctly": sum(b["reported_correctly"] for b in checked),
        "bad_missed": sorted(f"{b['input']}:{b['name']} ({b['fault']}): {b['reported_as']}"
                             for b in checked if not b["reported_correctly"]),
        "reported_but_not_injected": unexplained,
        "bad": checked, "long_names": long_names,
        "kills": [{"after_shards": s["after_shards"], "killed": s["landed"], "finished_then": s["finished_then"],
                   "failures_not_injected": s.get("failures_not_injected", [])} for s in kills],
        "interrupts": [s for s in stops if s["signal"] != "SIGKILL"],
        "changed_scan": refusal, "concurrent_render": concurrent, "full_disk": disk, "memory": memory,
        "shards": len(digests), "shards_identical_to_uninterrupted": sum(digests[n] == reference_digests.get(n)
                                                                         for n in digests),
        "datasets_identical": digests == reference_digests, "resume_converged": converged,
        "verify_problems": verify_problems,       # dataprep verify on the resumed dataset
        "exit_codes": {"final": code, "resume": resume_code, "uninterrupted": reference_code},
        "peaks": {"worker_peak_rss_bytes": _peak(records),
                  "main_peak_rss_bytes": main_peak,
                  "largest_process_peak_rss_bytes": max(j.largest_rss or 0 for j in (final, resume, reference))},
        "seconds": {"inputs": round(inputs_seconds, 1), "interrupted_runs": round(interrupted_seconds, 1),
                    "resume_with_nothing_to_do": round(resume.seconds, 2),
                    # run_job's own wall time of that resume (inventory, HDRI checks from the cache,
                    # plan, input comparison, manifest), without the interpreter and imports:
                    "resume_run_job": resume_summary["wall_seconds"] if resume_summary else None,
                    # includes the refused second render started beside it
                    "uninterrupted": round(reference.seconds, 1),
                    "full_disk": None if "skipped" in disk else round(disk["stopped_seconds"] + disk["resume_seconds"], 1),
                    "memory_jobs": round(sum(m["seconds"] for m in memory.values()), 1)},
    }
    result["kinds"] = kind_rows(result)
    (out / "results.json").write_text(json.dumps(result, indent=1, ensure_ascii=False) + "\n")
    return result


# ----------------------------------------------------------------------------------- figures

FAULT_LABELS = {
    "truncated_obj": "truncated OBJ", "cut_ply": "cut PLY", "cut_glb": "cut GLB", "nan_vertices": "NaN vertices",
    "no_albedo": "no albedo", "missing_texture": "texture named but missing", "absurd_scale": "absurd scale",
    "bad_sidecar": "bad scan.toml key", "two_meshes": "two meshes in a folder", "empty_folder": "empty folder",
    "fbx_only": "only an .fbx", "archive.zip": "archive in the scan root", ".DS_Store": "hidden file in the scan root",
    "random_bytes": "HDRI: random bytes", "truncated_exr": "HDRI: truncated EXR", "nan_pixels": "HDRI: NaN/inf pixels",
    "wrong_aspect": "HDRI: 3:1 aspect", "black": "HDRI: black", "negative": "HDRI: negative radiance",
    "outside_mtl_relative": "outside path: map_Kd ../../elsewhere/x.png",
    "outside_mtl_absolute": "outside path: map_Kd /absolute/x.png",
    "outside_sidecar": "outside path: scan.toml mesh = \"/absolute/x.ply\"",
    "huge_accessor_glb": "memory: 680-byte GLB, POSITION count 1e9, no bufferView",
    "deep_scan_tree": f"deep tree: {DEEP_LEVELS} nested folders under --scans",
    "deep_hdri_tree": f"deep tree: {DEEP_LEVELS} nested folders under --hdri",
    "long_ascii_name": "good scan named by 120 ASCII characters", "non_ascii_name": "good scan named 46 x \"ü\"",
    "SIGKILL": "SIGKILL to the process group", "SIGINT": "SIGINT to the process group (Ctrl-C)",
    "SIGTERM": "SIGTERM to the process group (a scheduler's stop)",
    "changed_scan": "a finished scan re-downloaded with other content",
    "second_render": "a second `dataprep render` on the same --out",
    "full_disk": "full disk (ENOSPC on --out), then more space",
    "huge_texture": "memory: 12000² PNG texture (0.45 MB on disk)",
    "huge_hdri": "memory: huge valid HDRI",
}
ISSUE_15 = {*SCAN_FAULTS, *ROOT_FAULTS, *HDRI_FAULTS}


def kind_rows(result: dict) -> list[dict]:
    """One row per kind of fault: injected, reported by name (correctly), good examples lost (in
    the job it was injected into), resume converged, workers' and main process's peak RSS."""
    rows = []
    lost, converged, peaks = result["good_examples_lost"], result["resume_converged"], result["peaks"]
    main = {"job": "main", "good_examples_lost": lost, "resume_converged": converged,
            "main_peak_rss_bytes": peaks["main_peak_rss_bytes"]}
    by_fault = {}
    for entry in result["bad"]:
        by_fault.setdefault(entry["fault"], []).append(entry)
    for fault, entries in by_fault.items():
        worker = [e["worker_peak_rss_bytes"] for e in entries if e.get("worker_peak_rss_bytes")]
        rows.append({**main, "kind": fault, "issue": 15 if fault in ISSUE_15 else 23,
                     "expected": f"{entries[0]['outcome']}: {entries[0]['words']}",
                     "injected": len(entries), "reported_by_name": sum(e["reported_correctly"] for e in entries),
                     "worker_peak_rss_bytes": max(worker) if worker else None})
    for fault, entry in result["long_names"].items():
        rows.append({**main, "kind": fault, "issue": 23, "expected": "good: both examples present",
                     "injected": 1, "reported_by_name": None, "good_examples_lost": 2 - entry["examples_present"],
                     "worker_peak_rss_bytes": entry["worker_peak_rss_bytes"]})
    for name in ("SIGKILL", *INTERRUPT_SIGNALS):
        stops = [s for s in ([{**k, "landed": k["killed"]} for k in result["kills"]] if name == "SIGKILL"
                             else [s for s in result["interrupts"] if s["signal"] == name]) if s["landed"]]
        rows.append({**main, "kind": name, "issue": 15 if name == "SIGKILL" else 23,
                     "expected": "no message possible" if name == "SIGKILL" else
                     f"exit {128 + getattr(signal, name)}, one line, nothing recorded as a failure",
                     "injected": len(stops),
                     "reported_by_name": None if name == "SIGKILL" else
                     sum(s["exit_code"] == 128 + getattr(signal, name) and s["message_ok"]
                         and not s["failures_not_injected"] for s in stops),
                     "worker_peak_rss_bytes": peaks["worker_peak_rss_bytes"],
                     "stopped_after_shards": [s["finished_then"] for s in stops],
                     "seconds_to_exit": [s.get("seconds_to_exit") for s in stops]})
    changed = result["changed_scan"]
    rows.append({**main, "kind": "changed_scan", "issue": 15, "expected": "resume refused, exit 2, naming file and shard",
                 "injected": 1, "reported_by_name": int(changed["exit_code"] == 2 and changed["names_file_and_shard"]),
                 "worker_peak_rss_bytes": peaks["worker_peak_rss_bytes"]})
    second = result["concurrent_render"]
    rows.append({**main, "kind": "second_render", "issue": 23, "expected": "refused, exit 2, naming the pid, touching nothing",
                 "injected": 1, "reported_by_name": int(second["second_exit_code"] == 2 and second["names_pid"]
                                                        and not second["files_touched_by_the_second"]
                                                        and second["lock_unchanged"] and second["first_still_running"]),
                 "resume_converged": result["datasets_identical"], "worker_peak_rss_bytes": None,
                 "main_peak_rss_bytes": None})
    disk = result["full_disk"]
    if "skipped" in disk:
        rows.append({"kind": "full_disk", "job": "full disk", "issue": 23, "expected": "skipped: " + disk["skipped"],
                     "injected": 0, "reported_by_name": None, "good_examples_lost": None, "resume_converged": None,
                     "worker_peak_rss_bytes": None, "main_peak_rss_bytes": None})
    else:
        rows.append({"kind": "full_disk", "job": "full disk", "issue": 23,
                     "expected": "exit 2, one line naming the path; resumed after a remount",
                     "injected": 1, "reported_by_name": int(disk["exit_code"] == 2 and disk["one_line"]
                                                            and disk["names_path"] and disk["says_resume"]),
                     "good_examples_lost": disk["examples_lost"], "resume_converged": disk["identical_to_reference"],
                     "worker_peak_rss_bytes": disk["worker_peak_rss_bytes"],
                     "main_peak_rss_bytes": disk["main_peak_rss_bytes"]})
    for name, side in result["memory"].items():
        [entry] = side["bad"]
        rows.append({"kind": name, "job": f"memory ({side['job']})", "issue": 23,
                     "expected": ("used, or refused naming --worker-memory" if entry["outcome"] == "usable"
                                  else f"{entry['outcome']}: {entry['words']}") + (
                         f" (under --worker-memory {TEXTURE_BUDGET_GIB})" if side["extra_arguments"] else
                         " (default budget)"),
                     "injected": 1, "reported_by_name": int(bool(entry.get("reported_correctly"))),
                     "good_examples_lost": side["good_examples_lost"], "resume_converged": side["converged"],
                     "worker_peak_rss_bytes": entry.get("worker_peak_rss_bytes") or side.get("worker_peak_rss_bytes"),
                     "main_peak_rss_bytes": side["main_peak_rss_bytes"]})
    return rows


def _gb(value) -> str:
    return "—" if not value else f"{value / 1e9:.2f} GB"


def kinds_markdown(result: dict) -> str:
    """The per-kind table of docs/reliability.md."""
    lines = ["| kind | job | injected | reported by name | good examples lost | resume converged | worker peak RSS | main process peak RSS |",
             "|---|---|---|---|---|---|---|---|"]
    for row in result["kinds"]:
        label = FAULT_LABELS.get(row["kind"], row["kind"])
        if row["kind"] == "huge_hdri" and "config" in result:
            width = result["config"]["hdri_width"]
            label += f" {width}x{width // 2} (half float, ZIP)"
        reported = "n/a" if row["reported_by_name"] is None else f"{row['reported_by_name']} of {row['injected']}"
        converged = {True: "yes", False: "NO", None: "—"}[row["resume_converged"]]
        lost = "—" if row["good_examples_lost"] is None else str(row["good_examples_lost"])
        lines.append(f"| {label} | {row['job']} | {row['injected']} | {reported} | {lost} | {converged} | "
                     f"{_gb(row['worker_peak_rss_bytes'])} | {_gb(row['main_peak_rss_bytes'])} |")
    return "\n".join(lines)


def markdown(result: dict) -> str:
    """The figures as the main table of docs/reliability.md."""
    changed, seconds = result["changed_scan"], result["seconds"]
    killed = [k for k in result["kills"] if k["killed"]]
    interrupts = [s for s in result["interrupts"] if s["landed"]]
    second, disk = result["concurrent_render"], result["full_disk"]
    rows = [
        ("inputs", f"{result['scans']} scan entries ({result['good_scans']} good, the two long names included), "
                   f"{result['hdris']} HDRIs ({result['good_hdris']} good), {result['bad_injected']} bad inputs injected "
                   "(scan root junk and the two deep trees included)"),
        ("examples expected / present", f"{result['examples_expected']} / {result['examples_present']}"),
        ("good examples lost", str(result["good_examples_lost"])),
        ("bad inputs reported by name with the expected reason", f"{result['bad_reported_correctly']} of {result['bad_injected']}"
         + (f" (missed: {', '.join(result['bad_missed'])})" if result["bad_missed"] else "")),
        ("entries reported that were not injected", str(len(result["reported_but_not_injected"]))),
        ("SIGKILLs", f"{len(killed)}, after " + ", ".join(str(k["finished_then"]) for k in killed)
         + f" of {result['shards']} shards"),
        ("SIGINT / SIGTERM", "; ".join(f"{s['signal']} after {s['finished_then']} shards: exit {s['exit_code']} in "
                                       f"{s.get('seconds_to_exit')} s, {'one line' if s.get('one_line') else 'NOT one line'}, "
                                       f"{len(s['failures_not_injected'])} failures recorded" for s in interrupts)),
        ("changed scan", f"{changed['scan']} ({changed['shard']}): resume refused with exit {changed['exit_code']}, "
                         f"naming file and shard: {'yes' if changed['names_file_and_shard'] else 'NO'}; "
                         "later runs with --rerender-changed re-rendered it (byte-identical to the reference)"),
        ("a second render on the folder of a running one", f"exit {second['second_exit_code']} in "
                                                           f"{second['second_seconds']} s: \"{second['message']}\"; files it touched: "
                                                           f"{len(second['files_touched_by_the_second'])}"),
        ("full disk", disk.get("skipped") or f"tmpfs of {disk['tmpfs_kib']} KiB ({DISK_FRACTION:.0%} of the dataset): exit "
                                             f"{disk['exit_code']} after {disk['stopped_seconds']} s with {disk['shards_kept']} "
                                             f"of {disk['shards']} shards kept, \"{disk['message']}\"; remounted at "
                                             f"{disk['remounted_kib']} KiB, resumed: byte-identical to the reference: "
                                             f"{'yes' if disk['identical_to_reference'] else 'NO'}"),
        ("shards byte-identical to an uninterrupted run", f"{result['shards_identical_to_uninterrupted']} of {result['shards']}"),
        ("resume overhead (a run that finds every shard finished)",
         f"{seconds['resume_with_nothing_to_do']} s for the command, {seconds.get('resume_run_job')} s of it in run_job"),
        ("wall time: inputs / interrupted runs / uninterrupted run / full disk / memory jobs",
         f"{seconds['inputs']} s / {seconds['interrupted_runs']} s / {seconds['uninterrupted']} s / "
         f"{seconds['full_disk']} s / {seconds['memory_jobs']} s"),
    ]
    return "\n".join(["| figure | value |", "|---|---|", *(f"| {a} | {b} |" for a, b in rows)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="test")
    parser.add_argument("--out", type=Path, default=Path("out/faults"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tables", type=Path, metavar="RESULTS_JSON",
                        help="only print the two tables of docs/reliability.md from a finished run's results.json")
    args = parser.parse_args()
    if args.tables:
        result = json.loads(args.tables.read_text())
        print(markdown(result))
        print()
        print(kinds_markdown(result))
        return
    start = time.perf_counter()
    result = run(args.out, args.size, args.seed)
    print(json.dumps(result, indent=1, ensure_ascii=False))
    print(markdown(result))
    print(kinds_markdown(result))
    print(f"total wall time: {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
