"""A render job over messy inputs (issue 15): a bad input costs only itself, every entry is
accounted for, and a changed input is noticed on resume.

The bad inputs are experiments.bad_inputs' (every kind the loaders refuse or skip), each written
by the test; every expectation (which entry fails or is skipped, and why) comes from the writer.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from dataprep.jobs.execute import RenderError, run_job
from dataprep.jobs.spec import parse_job
from dataprep.synth.procedural import write_synth_hdri, write_synth_person
from dataprep.checks.verify import verify_dataset
from experiments.bad_inputs import HDRI_FAULTS, ROOT_FAULTS, SCAN_FAULTS, write_bad_hdri, write_bad_scan, write_root_junk

JOB = {"seed": 3, "image": {"resolution": 24}, "render": {"spp": 4},
       "camera": {"views_per_scan": 2, "yaw_jitter_deg": 0.0, "pitch_jitter_deg": 0.0},
       "lighting": {"hdri": "random"}, "points": {"surface": 32, "near_per_sigma": 16, "uniform": 16},
       "output": {"examples_per_shard": 2}}


@pytest.fixture(scope="module")
def messy(tmp_path_factory):
    """Two good scans and two good HDRIs among one bad input of every kind."""
    base = tmp_path_factory.mktemp("messy")
    scans, hdri = base / "scans", base / "hdri"
    expected = {}
    for seed in (0, 1):
        write_synth_person(scans / f"good_{seed}", seed=seed)
        write_synth_hdri(hdri / f"good_{seed}.exr", width=64, seed=seed)
    for kind in SCAN_FAULTS:
        expected[("scan", kind)] = write_bad_scan(scans, kind, kind)
    for name in ROOT_FAULTS:
        expected[("scan", name)] = write_root_junk(scans, name)
    for kind in HDRI_FAULTS:
        expected[("hdri", f"{kind}.exr")] = write_bad_hdri(hdri / f"{kind}.exr", kind)
    (hdri / "README.txt").write_text("CC0, polyhaven\n")
    expected[("hdri", "README.txt")] = ("skipped", "not an HDRI")
    return scans, hdri, expected


def test_every_bad_input_costs_only_itself_and_is_accounted_for(messy, tmp_path):
    scans, hdri, expected = messy
    summary = run_job(parse_job(JOB), scans, hdri, tmp_path / "out", workers=0, progress=False)
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    # Every good example is there (the issue measured 0 of 8 when bad HDRIs were drawn).
    assert summary.examples == manifest["num_examples"] == 4
    good = {f"good_{s}_v00{k}" for s in (0, 1) for k in (0, 1)}
    assert {key for shard in manifest["shards"] for key in shard["examples"]} == good
    assert set(manifest["inputs"]["hdris"]) == {"good_0", "good_1"}
    # Every other entry is a failure or a skip, with the writer's reason, and nothing else is.
    outcomes = {}
    for failure in manifest["failures"]:
        kind = "hdri" if failure.get("hdri") else "scan"
        name = Path(failure["path"]).name if kind == "hdri" else failure["scan_id"]
        outcomes[(kind, name)] = ("failed", failure["reason"])
    for skip in manifest["inputs"]["skipped"]:
        outcomes[(skip["kind"], skip["path"])] = ("skipped", skip["reason"])
    assert set(outcomes) == set(expected)
    for entry, (outcome, words) in expected.items():
        assert outcomes[entry][0] == outcome and words in outcomes[entry][1], (entry, outcomes[entry])
    assert len(summary.refused_hdris) == len(HDRI_FAULTS)
    assert all(f["examples"] == [] for f in manifest["failures"] if f.get("hdri"))
    assert verify_dataset(tmp_path / "out").ok


def test_the_plan_depends_only_on_the_usable_hdris(messy, tmp_path):
    scans, hdri, _ = messy
    clean = tmp_path / "clean_hdri"
    clean.mkdir()
    for name in ("good_0.exr", "good_1.exr"):
        shutil.copy(hdri / name, clean / name)
    run_job(parse_job(JOB), scans, hdri, tmp_path / "messy", workers=0, progress=False)
    run_job(parse_job(JOB), scans, clean, tmp_path / "clean", workers=0, progress=False)
    fingerprints = [json.loads((tmp_path / d / "manifest.json").read_text())["plan_fingerprint"] for d in ("messy", "clean")]
    assert fingerprints[0] == fingerprints[1]


def test_a_folder_without_a_usable_hdri_stops_before_rendering(messy, tmp_path):
    scans, _, _ = messy
    bad = tmp_path / "bad_hdri"
    for kind in ("random_bytes", "nan_pixels"):
        write_bad_hdri(bad / f"{kind}.exr", kind)
    # nan_pixels: one pixel NaN in all 3 channels, one channel of another infinite: 4 values.
    with pytest.raises(RenderError, match=r"no usable HDRI: all 2 refused \(e\.g\. nan_pixels\.exr: HDRI has 4 NaN"):
        run_job(parse_job(JOB), scans, bad, tmp_path / "out", workers=0, progress=False)
    assert not list((tmp_path / "out").glob("shard-*"))


@pytest.fixture
def rendered(tmp_path):
    scans, hdri = tmp_path / "scans", tmp_path / "hdri"
    for seed in (0, 1, 2):
        write_synth_person(scans / f"p{seed}", seed=seed)
    write_synth_hdri(hdri / "sky.exr", width=64)
    out = tmp_path / "out"
    first = run_job(parse_job(JOB), scans, hdri, out, workers=0, progress=False)
    assert first.rendered_shards == 3
    return scans, hdri, out


def _shard_bytes(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.glob("shard-*.tar"))}


def test_a_changed_scan_is_refused_on_resume_and_rerendered_with_the_flag(rendered):
    scans, hdri, out = rendered
    before = _shard_bytes(out)
    texture = next((scans / "p1").glob("*.png"))
    data = bytearray(texture.read_bytes())
    texture.write_bytes(bytes(data))                                 # same bytes, new mtime: not a change
    os.utime(texture, ns=(1, 1))
    assert run_job(parse_job(JOB), scans, hdri, out, workers=0, progress=False).skipped_shards == 3
    write_synth_person(scans / "p1", seed=7)                          # a re-download under the same name
    # Seed 7 repaints the texture (its noise) and keeps the mesh: one file changed, one shard.
    with pytest.raises(RenderError, match=r"(?s)^1 input files changed since the 1 shards .*p1/albedo\.png "
                                          r"\(size \d+ -> \d+\): in shard-000001\.tar\n.*--rerender-changed"):
        run_job(parse_job(JOB), scans, hdri, out, workers=0, progress=False)
    assert _shard_bytes(out) == before                                # the refusal touched nothing
    again = run_job(parse_job(JOB), scans, hdri, out, workers=0, progress=False, rerender_changed=True)
    assert again.rendered_shards == 1 and again.skipped_shards == 2 and again.rerendered_shards == ["shard-000001.tar"]
    after = _shard_bytes(out)
    assert after["shard-000001.tar"] != before["shard-000001.tar"]
    assert {k: v for k, v in after.items() if k != "shard-000001.tar"} == \
           {k: v for k, v in before.items() if k != "shard-000001.tar"}
    assert run_job(parse_job(JOB), scans, hdri, out, workers=0, progress=False).skipped_shards == 3


def test_a_changed_hdri_and_an_added_file_are_noticed(rendered):
    scans, hdri, out = rendered
    write_synth_hdri(hdri / "sky.exr", width=64, seed=5)            # same name, other sky
    with pytest.raises(RenderError, match=r"(?s)3 shards .*sky\.exr \((content changed|size \d+ -> \d+)\)"):
        run_job(parse_job(JOB), scans, hdri, out, workers=0, progress=False)
    write_synth_hdri(hdri / "sky.exr", width=64, seed=0)            # restored: accepted again
    assert run_job(parse_job(JOB), scans, hdri, out, workers=0, progress=False).skipped_shards == 3
    (scans / "p2" / "extra_albedo.png").write_bytes((scans / "p2" / next(
        p.name for p in (scans / "p2").glob("*.png"))).read_bytes())
    with pytest.raises(RenderError, match=r"p2/extra_albedo\.png \(added\): in shard-000002\.tar"):
        run_job(parse_job(JOB), scans, hdri, out, workers=0, progress=False)


def test_a_fixed_failed_scan_is_a_change_too(tmp_path):
    scans, hdri = tmp_path / "scans", tmp_path / "hdri"
    write_synth_person(scans / "good", seed=0)
    write_bad_scan(scans, "broken", "truncated_obj")
    write_synth_hdri(hdri / "sky.exr", width=64)
    first = run_job(parse_job(JOB), scans, hdri, tmp_path / "out", workers=0, progress=False)
    assert first.examples == 2 and len(first.failures) == 1
    shutil.rmtree(scans / "broken")
    write_synth_person(scans / "broken", seed=1)                     # the user fixes the download
    with pytest.raises(RenderError, match="broken/"):
        run_job(parse_job(JOB), scans, hdri, tmp_path / "out", workers=0, progress=False)
    fixed = run_job(parse_job(JOB), scans, hdri, tmp_path / "out", workers=0, progress=False, rerender_changed=True)
    assert fixed.examples == 4 and fixed.failures == []


def test_scans_known_bad_at_discovery_cross_to_worker_processes(tmp_path):
    # A ScanSource carries its ScanError into the worker; it did not unpickle, and every shard of
    # the process pool broke (all 38 shards of the fault-injection job, with 2 workers).
    import pickle

    from dataprep.inputs.scan import ScanError
    error = pickle.loads(pickle.dumps(ScanError(Path("a/scan.toml"), "key 'unit': 'furlong'")))
    assert (error.path, error.reason, str(error)) == (Path("a/scan.toml"), "key 'unit': 'furlong'",
                                                      "a/scan.toml: key 'unit': 'furlong'")
    scans, hdri = tmp_path / "scans", tmp_path / "hdri"
    write_synth_person(scans / "good", seed=0)
    write_bad_scan(scans, "sidecar", "bad_sidecar")
    write_synth_hdri(hdri / "sky.exr", width=64)
    summary = run_job(parse_job(JOB), scans, hdri, tmp_path / "out", workers=1, progress=False)
    assert summary.broken_shards == [] and summary.examples == 2
    assert [f["scan_id"] for f in summary.failures] == ["sidecar"]


def test_recycled_workers_do_not_hang_the_job(tmp_path):
    # Python 3.11's ProcessPoolExecutor stops scheduling once a worker exits at max_tasks_per_child
    # while shards are queued (CPython gh-115634: 1 < per child < shards / workers); the job hung.
    import subprocess
    import sys

    import numpy as np
    import trimesh
    for i in range(6):
        ball = trimesh.creation.icosphere(subdivisions=2, radius=0.5 + 0.05 * i)
        ball.visual.vertex_colors = np.tile([200, 150, 100, 255], (len(ball.vertices), 1))
        (tmp_path / "scans" / f"b{i}").mkdir(parents=True)
        ball.export(tmp_path / "scans" / f"b{i}" / "b.ply")
    command = [str(Path(sys.executable).parent / "dataprep"), "render", "--scans", str(tmp_path / "scans"),
               "--job", str(Path(__file__).resolve().parents[3] / "render_jobs" / "ci_tiny.toml"),
               "--out", str(tmp_path / "out"), "--workers", "1", "--recycle-after-scans", "2", "--no-progress"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, start_new_session=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["rendered_shards"] == 6
