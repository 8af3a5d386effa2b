"""One scan cannot stop a job (issue 23): a worker that dies costs only its scan, Ctrl-C and SIGTERM
lose nothing, a full or read-only disk stops the job in one line, a second renderer on the same
folder is refused, and folder trees of any depth are inventoried.

The jobs run through the real command line in their own process group, as a user's would. Memory
exhaustion is real: the job runs in a memory cgroup (the kernel's OOM killer, as on a cluster node)
where this machine lets root make one, else that test is skipped with the reason.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import JobError, parse_job
from dataprep.synth.procedural import write_synth_hdri, write_synth_person
from dataprep.checks.verify import verify_dataset

ROOT = Path(__file__).resolve().parents[3]
CI_TINY = ROOT / "render_jobs" / "ci_tiny.toml"
DATAPREP = str(Path(sys.executable).parent / "dataprep")


def _inputs(base: Path, scans: int) -> tuple[Path, Path]:
    for i in range(scans):
        write_synth_person(base / "scans" / f"person_{i}", seed=i)
    write_synth_hdri(base / "hdri" / "sky.exr", width=64)
    return base / "scans", base / "hdri"


def _command(scans: Path, hdri: Path, out: Path, *extra: str) -> list[str]:
    return [DATAPREP, "render", "--scans", str(scans), "--hdri", str(hdri), "--job", str(CI_TINY),
            "--out", str(out), "--no-progress", *extra]


def _run(command, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(command, capture_output=True, text=True, timeout=900, start_new_session=True, **kwargs)


def _records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "records").glob("*.json"))]


# ------------------------------------------------------------------------------------ worker deaths

def _memory_cgroup(limit: int) -> Path | None:
    """A child memory cgroup of this process's own (v2 or v1) with ``limit`` bytes, or None."""
    for line in Path("/proc/self/cgroup").read_text().splitlines():
        hierarchy, controllers, path = line.split(":", 2)
        base = None
        if hierarchy == "0" and Path("/sys/fs/cgroup/cgroup.controllers").is_file():
            base, limit_file = Path("/sys/fs/cgroup") / path.lstrip("/"), "memory.max"
        elif "memory" in controllers.split(","):
            base, limit_file = Path("/sys/fs/cgroup/memory") / path.lstrip("/"), "memory.limit_in_bytes"
        if base is None or not base.is_dir():
            continue
        group = base / f"dataprep-test-{uuid.uuid4().hex[:8]}"
        try:
            group.mkdir()
            (group / limit_file).write_text(str(limit))
            if limit_file == "memory.limit_in_bytes" and (group / "memory.memsw.limit_in_bytes").exists():
                try:
                    (group / "memory.memsw.limit_in_bytes").write_text(str(limit))   # no escape into swap
                except OSError:
                    pass
            return group
        except OSError:
            if group.is_dir():
                group.rmdir()
    return None


def _write_huge_texture_scan(folder: Path, side: int) -> None:
    """A small mesh whose PNG texture is side x side (a constant colour: a few MB on disk)."""
    import trimesh
    folder.mkdir(parents=True)
    mesh = trimesh.creation.box(extents=(0.4, 1.7, 0.3))
    uv = np.c_[mesh.vertices[:, 0] + 0.5, mesh.vertices[:, 1] / 1.7 + 0.5]
    lines = ["mtllib box.mtl"] + [f"v {x} {y} {z}" for x, y, z in mesh.vertices]
    lines += [f"vt {u} {v}" for u, v in uv] + ["usemtl skin"]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in mesh.faces]
    (folder / "box.obj").write_text("\n".join(lines) + "\n")
    (folder / "box.mtl").write_text("newmtl skin\nmap_Kd skin.png\n")
    Image.new("RGB", (side, side), (180, 140, 120)).save(folder / "skin.png", compress_level=1)


def test_a_scan_that_exhausts_memory_costs_only_itself(tmp_path):
    # The measurement: one worker OOM-killed by its cgroup broke every shard of its pool
    # batch (0 of 5 good scans rendered), no manifest, and every resume died the same way.
    group = _memory_cgroup(1400 << 20)
    if group is None:
        pytest.skip("no writable memory cgroup here (needs root and cgroup v1/v2 memory); "
                    "worker deaths are tested by the fault-injection job's kill of a worker instead")
    try:
        scans, hdri = _inputs(tmp_path, 4)
        _write_huge_texture_scan(scans / "person_1x_huge", side=12000)   # 1.7 GB as float32 linear RGB (under PIL's bomb limit)
        out = tmp_path / "out"
        # The budget is set far above the cgroup so that neither the estimate nor RLIMIT_DATA stops
        # the scan first: what is tested is a worker the kernel kills.
        command = _command(scans, hdri, out, "--workers", "1", "--worker-memory", "64")
        procs = group / "cgroup.procs"
        done = _run(["sh", "-c", f'echo $$ > "{procs}" && exec "$@"', "sh", *command])
        assert done.returncode == 1, done.stderr[-3000:]
        summary = json.loads(done.stdout)
        assert summary["examples"] == 8 and summary["broken_shards"] == [] and summary["manifest"]
        manifest = json.loads((out / "manifest.json").read_text())
        [failure] = manifest["failures"]
        assert failure["scan_id"] == "person_1x_huge" and len(failure["examples"]) == 2
        assert "killed by signal 9" in failure["reason"] and "person_1x_huge" in failure["reason"]
        assert "out of memory" in failure["reason"]
        assert "person_1x_huge" in done.stderr
        # A resume does nothing new.
        again = _run(["sh", "-c", f'echo $$ > "{procs}" && exec "$@"', "sh", *command])
        assert json.loads(again.stdout)["rendered_shards"] == 0 and again.returncode == 1
        assert verify_dataset(out).ok
    finally:
        for _ in range(50):
            try:
                group.rmdir()
                break
            except OSError:
                time.sleep(0.1)


def _workers(pid: int) -> list[int]:
    """The pids of a job's worker processes (multiprocessing's spawned children, not its resource tracker)."""
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return []
    found = []
    for child in children:
        try:
            if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                found.append(int(child))
        except OSError:
            pass
    return found


def test_a_killed_worker_is_charged_to_its_scan_and_retried_once(tmp_path):
    # A SIGKILL from outside (a scheduler, the OOM killer sparing a neighbour) hits a good scan once:
    # its shard is re-run in a fresh worker and nothing is lost.
    scans, hdri = _inputs(tmp_path, 3)
    out = tmp_path / "out"
    job = subprocess.Popen(_command(scans, hdri, out, "--workers", "1"), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline, killed = time.time() + 120, None
    while time.time() < deadline and killed is None:
        workers = _workers(job.pid)
        if workers and len(list((out / "records").glob("*.json"))) >= 1:
            os.kill(workers[0], signal.SIGKILL)
            killed = workers[0]
        time.sleep(0.05)
    stdout, stderr = job.communicate(timeout=600)
    assert killed is not None and job.returncode == 0, stderr[-3000:]
    assert json.loads(stdout)["examples"] == 6
    assert json.loads((out / "manifest.json").read_text())["failures"] == []
    assert verify_dataset(out).ok


# --------------------------------------------------------------------------------- signals, locks

@pytest.mark.parametrize("signum, workers", [(signal.SIGINT, "1"), (signal.SIGTERM, "1"), (signal.SIGINT, "0")])
def test_an_interrupt_stops_at_once_and_loses_nothing(tmp_path, signum, workers):
    # Ctrl-C reaches the whole process group. Measured before: the worker went on rendering its
    # batch, the command ended 26 s later with a KeyboardInterrupt traceback, and the example being
    # rendered was recorded as a failure, so the resumed job "finished" without it.
    scans, hdri = _inputs(tmp_path, 6)
    out = tmp_path / "out"
    job = subprocess.Popen(_command(scans, hdri, out, "--workers", workers), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 180
    while time.time() < deadline and len(list((out / "records").glob("*.json"))) < 1:
        time.sleep(0.05)
    time.sleep(0.3)                                  # inside the next shard
    sent = time.perf_counter()
    os.killpg(job.pid, signum)
    stdout, stderr = job.communicate(timeout=60)
    seconds = time.perf_counter() - sent
    assert job.returncode == 128 + signum, stderr[-3000:]
    assert seconds < 5, seconds
    assert "Traceback" not in stderr
    [line] = [line for line in stderr.splitlines() if line.strip()]
    assert "interrupted" in line and "re-run the same command" in line
    finished = _records(out)
    assert finished and all(r["failures"] == [] for r in finished)
    assert len(finished) < 6
    resumed = _run(_command(scans, hdri, out, "--workers", workers))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = json.loads(resumed.stdout)
    assert summary["examples"] == 12 and summary["failures"] == 0
    assert summary["skipped_shards"] == len(finished)
    assert [name for name in os.listdir(out) if name.endswith(".partial")] == []
    assert verify_dataset(out).ok


def test_a_second_render_on_the_same_folder_is_refused_while_the_first_runs(tmp_path):
    # Measured before: both rendered everything (the result correct, the compute doubled).
    scans, hdri = _inputs(tmp_path, 12)
    out = tmp_path / "out"
    first = subprocess.Popen(_command(scans, hdri, out, "--workers", "1"), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "records").is_dir():
        time.sleep(0.05)
    # A second full run, and a slice of a batch array (slices share a folder, but not with a full run).
    second = _run(_command(scans, hdri, out, "--workers", "1"))
    slice_run = _run(_command(scans, hdri, out, "--task-index", "0", "--num-tasks", "2"))
    still_running = first.poll() is None
    first.communicate(timeout=600)
    assert still_running, "the first job ended before the others were tried: make it longer"
    for refused in (second, slice_run):
        assert refused.returncode == 2, refused.stderr[-2000:]
        assert f"pid {first.pid}" in refused.stderr and "being rendered" in refused.stderr
        assert "Traceback" not in refused.stderr
    assert first.returncode == 0
    after = _run(_command(scans, hdri, out))
    assert after.returncode == 0 and json.loads(after.stdout)["rendered_shards"] == 0


def test_slices_of_a_batch_array_run_side_by_side_but_not_twice(tmp_path):
    from dataprep.jobs.lock import FolderBusy, hold
    with hold(tmp_path, 0, 2), hold(tmp_path, 1, 2):
        with pytest.raises(FolderBusy, match="slice 0 of 2"):
            with hold(tmp_path, 0, 2):
                pass
        with pytest.raises(FolderBusy, match="being rendered"):
            with hold(tmp_path):
                pass
    with hold(tmp_path):
        pass


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_disk_stops_the_job_at_once_and_the_resume_after_freeing_space_is_whole(tmp_path):
    scans, hdri = _inputs(tmp_path, 8)
    disk = tmp_path / "disk"
    if os.geteuid() != 0 or not _tmpfs(disk, "120k"):
        pytest.skip("needs root to mount a small tmpfs")
    try:
        out = disk / "out"
        done = _run(_command(scans, hdri, out, "--workers", "1"))
        assert done.returncode == 2, done.stderr[-3000:]
        [line] = [line for line in done.stderr.splitlines() if line.strip()]
        assert "No space left on device" in line and str(out) in line and "re-run the same command" in line
        kept = len(_records(out))
        assert kept < 8
        # Measured before: every remaining shard was still rendered, then lost at write.
        subprocess.run(["mount", "-o", "remount,size=20m", str(disk)], check=True)
        resumed = _run(_command(scans, hdri, out, "--workers", "1"))
        assert resumed.returncode == 0, resumed.stderr[-3000:]
        assert json.loads(resumed.stdout)["examples"] == 16
        assert verify_dataset(out).ok
        # A read-only output folder: one line, not a traceback.
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        refused = _run(_command(scans, hdri, disk / "other", "--workers", "1"))
        assert refused.returncode == 2 and "Traceback" not in refused.stderr
        assert "Read-only file system" in refused.stderr and str(disk / "other") in refused.stderr
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


# ------------------------------------------------------------------------- inventory and planning

@pytest.fixture
def deep_inputs(tmp_path):
    from experiments.bad_inputs import remove_deep_tree, write_deep_tree
    scans, hdri = _inputs(tmp_path, 1)
    write_deep_tree(scans / "deep", 1200, leaf="deep.obj")
    write_deep_tree(hdri / "deep", 1200, leaf="deep.exr")
    yield scans, hdri
    remove_deep_tree(scans / "deep")
    remove_deep_tree(hdri / "deep")


def test_a_very_deep_folder_tree_is_skipped_with_a_reason(deep_inputs, tmp_path):
    # Measured before: a 1,200-deep tree under --scans or --hdri was a RecursionError for the job.
    scans, hdri = deep_inputs
    summary = run_job(parse_job({"image": {"resolution": 24}, "camera": {"views_per_scan": 1},
                                 "render": {"spp": 1}, "points": {"surface": 8, "near_per_sigma": 4, "uniform": 4}}),
                      scans, hdri, tmp_path / "out", workers=0, progress=False)
    assert summary.examples == 1
    reasons = {s["path"]: s["reason"] for s in summary.skipped_inputs}
    assert "a deeper tree is not searched" in reasons["deep"]
    [hdri_skip] = [s for s in summary.skipped_inputs if s["kind"] == "hdri"]
    assert "deeper than 16 levels" in hdri_skip["reason"] and hdri_skip["path"].startswith("deep/d/d")


@pytest.mark.parametrize("section, key, value", [("camera", "views_per_scan", 10_000_000),
                                                 ("points", "surface", 1_000_000_000),
                                                 ("image", "resolution", 100_000)])
def test_job_values_that_would_exhaust_memory_are_refused_at_load(section, key, value):
    with pytest.raises(JobError, match=rf"\[{section}\] {key}: must be at most"):
        parse_job({section: {key: value}})


def test_a_job_whose_shard_cannot_fit_a_worker_is_refused_before_rendering(tmp_path):
    from dataprep.jobs.execute import RenderError
    scans, hdri = _inputs(tmp_path, 1)
    job = parse_job({"image": {"resolution": 2048}, "camera": {"views_per_scan": 64},
                     "output": {"examples_per_shard": 64}})
    with pytest.raises(RenderError, match=r"one shard of this job needs an estimated .*\(--worker-memory\)"):
        run_job(job, scans, hdri, tmp_path / "out", workers=1, worker_memory=2 << 30, progress=False)
    assert not (tmp_path / "out").exists()


def test_the_plan_difference_names_only_what_changed(tmp_path):
    from dataprep.jobs.execute import RenderError
    scans, hdri = _inputs(tmp_path, 1)
    job = {"image": {"resolution": 24}, "camera": {"views_per_scan": 1, "fov_deg": [30.0, 31.0]}, "render": {"spp": 1},
           "points": {"surface": 8, "near_per_sigma": 4, "uniform": 4}}
    run_job(parse_job(job), scans, hdri, tmp_path / "out", workers=0, progress=False)
    with pytest.raises(RenderError, match=r"the job differs \(seed\)"):
        run_job(parse_job({**job, "seed": 5}), scans, hdri, tmp_path / "out", workers=0, progress=False)
    changed = {**job, "render": {"spp": 2}}
    with pytest.raises(RenderError, match=r"the job differs \(render\.spp\)"):
        run_job(parse_job(changed), scans, hdri, tmp_path / "out", workers=0, progress=False)


def test_a_shard_the_tar_format_refuses_costs_its_scans_not_the_job(tmp_path, monkeypatch):
    from dataprep.format import shards
    scans, hdri = _inputs(tmp_path, 2)
    real = shards.write_shard

    def refuse_first(path, members):
        if members and Path(path).name == "shard-000000.tar":
            raise ValueError("a member name the format cannot hold")
        return real(path, members)

    monkeypatch.setattr(shards, "write_shard", refuse_first)
    summary = run_job(parse_job({"image": {"resolution": 24}, "camera": {"views_per_scan": 1}, "render": {"spp": 1},
                                 "points": {"surface": 8, "near_per_sigma": 4, "uniform": 4},
                                 "output": {"examples_per_shard": 1}}),
                      scans, hdri, tmp_path / "out", workers=0, progress=False)
    assert summary.manifest is not None and summary.examples == 1
    [failure] = summary.failures
    assert failure["scan_id"] == "person_0" and "cannot write shard shard-000000.tar" in failure["reason"]


def test_a_shard_keeps_only_as_many_hdris_loaded_as_its_share_of_the_budget(tmp_path):
    # A shard of paper_512 draws ~180 of 500 maps; keeping every one loaded, 4k maps would hold 18 GB.
    from dataprep.inputs.hdri import load_environment
    from dataprep.inputs.scan import ScanError
    from dataprep.jobs.worker import _HdriCache
    paths = {}
    for i in range(4):
        write_synth_hdri(tmp_path / f"sky_{i}.exr", width=64, seed=i)
        paths[f"sky_{i}"] = tmp_path / f"sky_{i}.exr"
    (tmp_path / "broken.exr").write_bytes(b"not an exr")
    paths["broken"] = tmp_path / "broken.exr"
    one = load_environment(paths["sky_0"]).radiance.nbytes
    cache = _HdriCache(paths, max_bytes=2 * one)
    for name in ("sky_0", "sky_1", "sky_2", "sky_0", "sky_3"):
        environment = cache.get(name)
        assert environment.hdri_id == name
        assert np.array_equal(environment.radiance, load_environment(paths[name]).radiance)
    with pytest.raises(ScanError):
        cache.get("broken")
    kept = [k for k, v in cache.loaded.items() if not isinstance(v, ScanError)]
    assert kept == ["sky_0", "sky_3"]                 # the two most recently used, within 2 maps
    tiny = _HdriCache(paths, max_bytes=1)             # the map in use stays even over the limit
    assert tiny.get("sky_1").hdri_id == "sky_1" and tiny.get("sky_2").hdri_id == "sky_2"
    assert list(tiny.loaded) == ["sky_2"]
