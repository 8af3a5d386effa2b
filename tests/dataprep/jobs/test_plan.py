"""Planning is a pure function of the job and the inputs: seeds come from (job seed, scan id,
view index) only; slices partition the shards."""
import dataclasses
import hashlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from dataprep.jobs.spec import JobSpec, parse_job
from dataprep.jobs.plan import example_seed, make_plan, plan_example
from dataprep.inputs.scans import ScanSource


def _sources(ids):
    return [ScanSource(i, Path(f"/scans/{i}"), Path(f"/scans/{i}/{i}.obj")) for i in ids]


def _job(**output):
    return parse_job({"camera": {"views_per_scan": 3}, "output": {"examples_per_shard": 6, **output}})


def test_plan_does_not_depend_on_discovery_order():
    hdris = [Path("/h/b.exr"), Path("/h/a.hdr")]
    one = make_plan(_job(), _sources(["a", "b", "c"]), hdris)
    two = make_plan(_job(), _sources(["c", "a", "b"]), list(reversed(hdris)))
    assert one.fingerprint() == two.fingerprint()
    assert [s.scan_ids for s in one.shards] == [("a", "b"), ("c",)]  # 6 // 3 = 2 scans per shard


def test_an_examples_draws_depend_only_on_its_own_identity():
    full = {e.key: e for s in make_plan(_job(), _sources(["a", "b", "c"]), [Path("/h/x.exr")]).shards
            for e in s.examples}
    fewer = {e.key: e for s in make_plan(_job(), _sources(["b", "c"]), [Path("/h/x.exr")]).shards
             for e in s.examples}
    for key, example in fewer.items():
        assert full[key] == example  # removing scan "a" changes nothing about "b" and "c"
    assert full["b_v001"].seed == example_seed(0, "b", 1)
    assert len({e.seed for e in full.values()}) == len(full)


def test_seed_changes_every_draw_and_views_are_spread_in_yaw():
    job = _job()
    plan = make_plan(job, _sources(["a"]), [])
    other = make_plan(parse_job({**{"seed": 1}, "camera": {"views_per_scan": 3}}), _sources(["a"]), [])
    yaws = [e.yaw_deg for e in plan.shards[0].examples]
    for k, yaw in enumerate(yaws):
        nominal = 120.0 * k
        assert min(abs(yaw - nominal), 360 - abs(yaw - nominal)) <= JobSpec().camera.yaw_jitter_deg
    assert [e.seed for e in plan.shards[0].examples] != [e.seed for e in other.shards[0].examples]
    assert all(e.hdri_id is None for e in plan.shards[0].examples)


def test_slices_partition_the_shards():
    plan = make_plan(parse_job({"camera": {"views_per_scan": 2}, "output": {"examples_per_shard": 2}}),
                     _sources([f"s{i}" for i in range(7)]), [])
    slices = [plan.slice(i, 3) for i in range(3)]
    names = [s.name for part in slices for s in part]
    assert sorted(names) == sorted(s.name for s in plan.shards) and len(names) == len(set(names)) == 7


# --- the documented draws (docs/jobs.md, "Seeds" and "Per-example values"), re-implemented here ----------------

def documented_seed(job_seed: int, scan_id: str, view_index: int) -> int:
    """docs/jobs.md: int.from_bytes(sha256(f"{job seed}/{scan_id}/{view_index}")[:8], "little") >> 1."""
    return int.from_bytes(hashlib.sha256(f"{job_seed}/{scan_id}/{view_index}".encode()).digest()[:8], "little") >> 1


def documented_draws(job: dict, scan_id: str, k: int, hdris: list[str], g: int = 0) -> dict:
    """The seven draws of docs/jobs.md in their documented order, from numpy.random.default_rng(seed),
    written from the page and not from dataprep.jobs.plan; `g` is the example's number in the job's order."""
    cam, light = job.get("camera", {}), job.get("lighting", {})
    views, span = cam.get("views_per_scan", 8), cam.get("yaw_span_deg", 360.0)
    yaw_j, pitch_j, roll_j = cam.get("yaw_jitter_deg", 10.0), cam.get("pitch_jitter_deg", 10.0), cam.get("roll_jitter_deg", 0.0)
    fov = cam.get("fov_deg", [25.0, 35.0])
    rng = np.random.default_rng(documented_seed(job.get("seed", 0), scan_id, k))
    yaw = (span * k / views + rng.uniform(-yaw_j, yaw_j)) % 360.0                  # 1
    pitch = cam.get("pitch_deg", 0.0) + rng.uniform(-pitch_j, pitch_j)              # 2
    roll = rng.uniform(-roll_j, roll_j)                                             # 3
    fov_deg = rng.uniform(*fov) if isinstance(fov, list) else fov                   # 4
    pick = min(int(rng.uniform() * len(hdris)), max(0, len(hdris) - 1))             # 5: always one draw
    rotation = rng.uniform(0.0, 360.0)                                              # 6
    ev = light.get("ev", 0.0) + rng.uniform(-light.get("ev_jitter", 0.5), light.get("ev_jitter", 0.5))   # 7
    if light.get("rotation", "random") == "fixed":
        rotation = light.get("rotation_deg", 0.0)
    hdri = None
    if hdris:
        hdri = hdris[pick] if light.get("hdri", "random") == "random" else hdris[g % len(hdris)]
    return {"yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": roll, "fov_deg": fov_deg, "hdri_id": hdri,
            "rotation_deg": rotation, "ev": ev}


JOBS = {
    "defaults": {},
    "seeded, narrow yaw arc, roll": {"seed": -12, "camera": {"views_per_scan": 5, "yaw_span_deg": 90.0,
                                                            "roll_jitter_deg": 3.0, "fov_deg": [20.0, 22.0]}},
    "front only, cycle, fixed rotation, ev": {"camera": {"views_per_scan": 4, "yaw_span_deg": 0.0},
                                               "lighting": {"hdri": "cycle", "rotation": "fixed", "rotation_deg": 45.0,
                                                            "ev": -1.0, "ev_jitter": 0.25}},
    "no jitter at all": {"seed": 7, "camera": {"views_per_scan": 2, "yaw_jitter_deg": 0.0, "pitch_jitter_deg": 0.0},
                         "lighting": {"ev_jitter": 0.0}},
}


@pytest.mark.parametrize("name", JOBS)
@pytest.mark.parametrize("hdri_count", [0, 1, 3])
def test_plan_follows_the_documented_draws(name, hdri_count):
    spec = JOBS[name]
    job = parse_job(spec)
    hdris = [f"sky_{i}" for i in range(hdri_count)]
    views = job.camera.views_per_scan
    for position, scan_id in enumerate(("b", "spot")):           # sorted by id: b is scan 0
        for k in range(views):
            task = plan_example(job, scan_id, k, hdris, position * views + k)
            assert task.seed == documented_seed(job.seed, scan_id, k)
            expected = documented_draws(spec, scan_id, k, hdris, position * views + k)
            drawn = {field: getattr(task, field) for field in expected}
            assert drawn == pytest.approx(expected), (name, scan_id, k)


def test_the_numbers_quoted_in_docs_jobs_md():
    """docs/jobs.md quotes these; the hand re-implementation above must give them too."""
    assert documented_seed(7, "spot", 0) == 156316390181818443 and 156316390181818443 & 0xFFFFFFFF == 3176910923
    for n in (0, 1, 2, 5):   # draw 5 always consumes one number, so the HDRI count changes nothing else
        drawn = documented_draws({}, "scan", 0, [f"h{i}" for i in range(n)])
        assert round(drawn["rotation_deg"], 2) == 96.82 and round(drawn["ev"], 3) == -0.183
        assert drawn == pytest.approx({f: getattr(plan_example(parse_job({}), "scan", 0, [f"h{i}" for i in range(n)], 0), f)
                                       for f in drawn})


def test_a_misordered_draw_is_caught():
    """Control: swapping two draws of the documented order (rotation before the HDRI pick) changes the values."""
    rng = np.random.default_rng(documented_seed(0, "scan", 0))
    [rng.uniform() for _ in range(4)]
    swapped_rotation = rng.uniform(0.0, 360.0)
    assert round(swapped_rotation, 2) != round(plan_example(parse_job({}), "scan", 0, ["a", "b"], 0).rotation_deg, 2)


def test_cycle_spreads_every_hdri_over_the_global_example_order():
    # 500 HDRIs, 8 views per scan: the old rule (view index) used HDRIs 0-7 only (issue 15).
    job = parse_job({"camera": {"views_per_scan": 8}, "lighting": {"hdri": "cycle"}, "output": {"examples_per_shard": 16}})
    scans = [ScanSource(f"s{i:03d}", Path(f"s{i:03d}"), Path(f"s{i:03d}/m.obj")) for i in range(130)]
    hdris = [Path(f"sky_{i:03d}.exr") for i in range(500)]
    plan = make_plan(job, scans, hdris)
    used = Counter(e.hdri_id for shard in plan.shards for e in shard.examples)
    assert plan.num_examples == 1040 and len(used) == 500                  # every HDRI is used
    assert set(used.values()) == {2, 3} and sum(v == 3 for v in used.values()) == 1040 - 2 * 500
    # Example g (scans sorted by id, then views) has HDRI g mod 500, whichever shard holds it.
    order = [e for shard in plan.shards for e in shard.examples]
    assert [e.hdri_id for e in order[:3]] == ["sky_000", "sky_001", "sky_002"]
    assert order[503].hdri_id == "sky_003" and order[503].key == "s062_v007"
    # The rule is part of the fingerprint: a plan by the view-index rule cannot match this one.
    random_plan = make_plan(dataclasses.replace(job, lighting=dataclasses.replace(job.lighting, hdri="random")),
                            scans, hdris)
    assert random_plan.fingerprint() != plan.fingerprint()
