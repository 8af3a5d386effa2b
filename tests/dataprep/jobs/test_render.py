"""`dataprep render` end to end: identical datasets whatever the executor, worker count, slicing
or a kill -9 in the middle; one broken scan is reported and does not stop the job."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import parse_job
from dataprep.format.manifest import merge_slice_manifests
from dataprep.synth.procedural import write_synth_hdri, write_synth_person

JOB = {"image": {"resolution": 24}, "camera": {"views_per_scan": 2},
       "render": {"spp": 4}, "lighting": {"hdri": "cycle"},
       "points": {"surface": 64, "near_per_sigma": 32, "uniform": 16},
       "output": {"examples_per_shard": 2}}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("inputs")
    for k, name in enumerate(("alice", "bob", "carol")):
        write_synth_person(root / "scans" / name, seed=k)
    write_synth_hdri(root / "hdri" / "sky_a.exr", width=32, seed=0)
    write_synth_hdri(root / "hdri" / "sky_b.exr", width=32, seed=1)
    return root / "scans", root / "hdri"


def _dataset(out: Path) -> dict:
    """Everything that makes up a dataset: shard bytes and the manifest."""
    files = {p.name: p.read_bytes() for p in sorted(out.glob("shard-*.tar"))}
    files["manifest.json"] = (out / "manifest.json").read_bytes()
    return files


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    summary = run_job(parse_job(JOB), *inputs, out, workers=0, progress=False)
    assert summary.ok and summary.examples == 6 and summary.rendered_shards == 3
    return _dataset(out)


def test_manifest_lists_inputs_shards_and_versions(reference):
    manifest = json.loads(reference["manifest.json"])
    assert manifest["num_examples"] == 6 and len(manifest["shards"]) == 3
    assert manifest["shards"][0]["examples"] == ["alice_v000", "alice_v001"]
    assert set(manifest["inputs"]["scans"]["bob"]["files"]) == {"bob/synth_person.obj", "bob/synth_person.mtl",
                                                                "bob/albedo.png"}
    assert len(manifest["inputs"]["hdris"]["sky_a"]["sha256"]) == 64
    assert manifest["software"]["mitsuba"] == "3.9.1" and manifest["failures"] == []


def test_one_and_two_workers_give_the_same_dataset(inputs, reference, tmp_path):
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        assert run_job(parse_job(JOB), *inputs, out, workers=workers, progress=False).ok
        assert _dataset(out) == reference, workers


def test_slices_merged_equal_the_full_job(inputs, reference, tmp_path):
    out = tmp_path / "sliced"
    for index in (1, 0):  # any order
        summary = run_job(parse_job(JOB), *inputs, out, workers=0, task_index=index, num_tasks=2, progress=False)
        assert summary.ok
    assert not (out / "manifest.json").exists()
    merge_slice_manifests(out)
    assert _dataset(out) == reference


def test_rerun_skips_finished_shards_and_changes_nothing(inputs, reference, tmp_path):
    out = tmp_path / "again"
    run_job(parse_job(JOB), *inputs, out, workers=0, progress=False)
    summary = run_job(parse_job(JOB), *inputs, out, workers=0, progress=False)
    assert summary.skipped_shards == 3 and summary.rendered_shards == 0
    assert _dataset(out) == reference


def test_another_job_in_the_same_folder_is_refused(inputs, tmp_path):
    from dataprep.jobs.execute import RenderError

    out = tmp_path / "mixed"
    run_job(parse_job(JOB), *inputs, out, workers=0, progress=False)
    with pytest.raises(RenderError, match="another plan.s dataset .*the job differs"):
        run_job(parse_job({**JOB, "seed": 3}), *inputs, out, workers=0, progress=False)


def test_broken_scan_among_good_ones_is_reported_and_the_rest_is_complete(inputs, reference, tmp_path):
    scans = tmp_path / "scans"
    shutil.copytree(inputs[0], scans)
    (scans / "broken").mkdir()
    (scans / "broken" / "broken.obj").write_text("v 0 0 0 1 0 0\nv 1 0 nan 1 0 0\nv 0 1 0 1 0 0\nf 1 2 3\n")
    out = tmp_path / "out"
    summary = run_job(parse_job(JOB), scans, inputs[1], out, workers=1, progress=False)
    assert not summary.ok and summary.examples == 6
    [failure] = summary.failures
    assert failure["path"].endswith("broken/broken.obj") and "NaN" in failure["reason"]
    assert failure["examples"] == ["broken_v000", "broken_v001"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["failures"][0]["scan_id"] == "broken"
    good = {s["name"]: s["examples"] for s in manifest["shards"] if s["count"]}
    assert sorted(k for keys in good.values() for k in keys) == sorted(
        k for s in json.loads(reference["manifest.json"])["shards"] for k in s["examples"])
    # The broken scan sorts first: its shard is empty (and recorded), the others are the reference's
    # examples in new shard positions, byte for byte (each example depends only on itself).
    cli = subprocess.run([sys.executable, "-m", "dataprep.cli", "render", "--scans", str(scans), "--hdri",
                          str(inputs[1]), "--out", str(out), "--no-progress"] + _job_args(tmp_path),
                         capture_output=True, text=True)
    assert cli.returncode == 1 and "broken/broken.obj" in cli.stderr and "1 failures" in cli.stderr


def _write_job(path: Path, job: dict) -> Path:
    """A job dict as the TOML file the CLI takes (JSON scalars and lists are valid TOML values)."""
    path.write_text("\n".join(f"[{section}]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in values.items())
                              for section, values in job.items()) + "\n")
    return path


def _job_args(tmp_path):
    return ["--job", str(_write_job(tmp_path / "job.toml", JOB))]


def test_ray_executor_on_a_local_instance_gives_the_same_dataset(inputs, reference, tmp_path):
    ray = pytest.importorskip("ray")
    out = tmp_path / "ray"
    try:
        summary = run_job(parse_job(JOB), *inputs, out, ray_address="local", progress=False)
    finally:
        ray.shutdown()
    assert summary.ok
    assert _dataset(out) == reference


def test_kill_9_mid_job_then_rerun_equals_an_uninterrupted_run(inputs, tmp_path):
    # A slower job (more pixels and samples) so that the kill lands while a shard is being rendered.
    job = {**JOB, "image": {"resolution": 96}, "render": {"spp": 64}}
    job_file = _write_job(tmp_path / "slow.toml", job)
    command = [sys.executable, "-m", "dataprep.cli", "render", "--scans", str(inputs[0]), "--hdri", str(inputs[1]),
               "--job", str(job_file), "--workers", "1", "--no-progress"]
    killed = tmp_path / "killed"
    process = subprocess.Popen(command + ["--out", str(killed)], start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list((killed / "records").glob("*.json")) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)  # into the next shard
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    finished = len(list((killed / "records").glob("*.json")))
    assert 1 <= finished < 3, "the kill must land before the job finished"
    assert not (killed / "manifest.json").exists()
    rerun = subprocess.run(command + ["--out", str(killed)], capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert json.loads(rerun.stdout)["skipped_shards"] == finished
    assert not list(killed.glob(".*.partial"))
    clean = tmp_path / "clean"
    subprocess.run(command + ["--out", str(clean)], check=True, capture_output=True)
    assert _dataset(killed) == _dataset(clean)


def test_a_failure_on_the_finishing_thread_fails_only_its_example(inputs, reference, tmp_path, monkeypatch):
    # Point samples and encoding run beside the rendering (dataprep.jobs.worker): an error there must be
    # recorded against its own example, in task order, and leave the others byte-identical.
    from dataprep.jobs import worker
    from dataprep.jobs.plan import example_seed

    job = parse_job(JOB)
    doomed = example_seed(job.seed, "bob", 1)

    class FailingSampler(worker.PointSampler):
        def sample(self, camera, settings, seed):
            if seed == doomed:
                raise ValueError("injected point-sampling failure")
            return super().sample(camera, settings, seed)

    monkeypatch.setattr(worker, "PointSampler", FailingSampler)
    out = tmp_path / "out"
    summary = run_job(job, *inputs, out, workers=0, progress=False)
    [failure] = summary.failures
    assert failure["examples"] == ["bob_v001"] and "injected point-sampling failure" in failure["reason"]
    assert failure["scan_id"] == "bob" and summary.examples == 5
    ours, theirs = _dataset(out), reference
    changed = [name for name in ours if name != "manifest.json" and ours[name] != theirs[name]]
    assert len(changed) == 1  # only bob's shard differs (it lacks bob_v001)
