"""Planning is a pure function of the job and the inputs: seeds come from (job seed, scan id,
view index) only; slices partition the shards."""
from pathlib import Path

from dataprep.jobs import JobSpec, parse_job
from dataprep.plan import example_seed, make_plan
from dataprep.scans import ScanSource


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
