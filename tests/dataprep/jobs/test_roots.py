"""Several scan collections (and HDRI folders) in one job (issue 26, item 3): `--scans A --scans B`
with folders of the same name in both, ids prefixed with the collection's folder name, paths
relative to the common parent, the job resumable; clashes refused naming both paths."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from dataprep import cli as dataprep_cli
from dataprep.inputs.roots import as_roots, scans_in_roots
from dataprep.inputs.scan import ScanError
from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.synth.procedural import write_synth_hdri, write_synth_person

ROOT = Path(__file__).resolve().parents[3]
JOB = ROOT / "render_jobs" / "ci_tiny.toml"


@pytest.fixture(scope="module")
def collections(tmp_path_factory) -> Path:
    """data/renderpeople/ann, data/thuman/ann (the same folder name) and data/thuman/bob; two HDRI folders."""
    data = tmp_path_factory.mktemp("collections")
    write_synth_person(data / "renderpeople" / "ann", seed=0)
    write_synth_person(data / "thuman" / "ann", seed=1)
    write_synth_person(data / "thuman" / "bob", seed=2)
    write_synth_hdri(data / "sky_a" / "noon.exr", seed=0)
    write_synth_hdri(data / "sky_b" / "dusk.exr", seed=1)
    return data


def test_ids_are_prefixed_with_their_collections_folder_and_paths_relative_to_the_common_parent(collections):
    sources, _ = scans_in_roots(as_roots([collections / "renderpeople", collections / "thuman"]))
    assert [s.scan_id for s in sources] == ["renderpeople_ann", "thuman_ann", "thuman_bob"]
    one, _ = scans_in_roots(as_roots(collections / "thuman"))        # one folder: ids as always
    assert [s.scan_id for s in one] == ["ann", "bob"]


def test_a_job_over_two_collections_renders_records_both_and_resumes(collections, tmp_path):
    out = tmp_path / "ds"
    roots = [collections / "renderpeople", collections / "thuman"]
    hdris = [collections / "sky_a", collections / "sky_b"]
    summary = run_job(load_job(JOB), roots, hdris, out, workers=0, progress=False)
    assert summary.ok and summary.rendered_shards > 0
    manifest = json.loads((out / "manifest.json").read_text())
    inputs = manifest["inputs"]
    assert inputs["scans_root"] == str(collections.resolve()) and inputs["scans_roots"] == [str(r.resolve()) for r in roots]
    assert inputs["hdri_roots"] == [str(h.resolve()) for h in hdris]
    assert {k: v["mesh"] for k, v in inputs["scans"].items()} == {
        "renderpeople_ann": "renderpeople/ann/synth_person.obj", "thuman_ann": "thuman/ann/synth_person.obj",
        "thuman_bob": "thuman/bob/synth_person.obj"}
    assert sorted(inputs["hdris"]) == ["dusk", "noon"] and inputs["hdris"]["noon"]["file"] == "sky_a/noon.exr"
    keys = sorted(k for s in manifest["shards"] for k in s["examples"])
    assert {k.rsplit("_v", 1)[0] for k in keys} == {"renderpeople_ann", "thuman_ann", "thuman_bob"}
    again = run_job(load_job(JOB), roots, hdris, out, workers=0, progress=False)
    assert again.rendered_shards == 0 and again.skipped_shards == summary.rendered_shards


def test_bare_ids_refuse_an_id_found_in_two_collections_naming_both(collections):
    with pytest.raises(ScanError) as error:
        scans_in_roots(as_roots([collections / "renderpeople", collections / "thuman"]), bare_ids=True)
    assert str(error.value) == (f"{(collections / 'thuman' / 'ann').resolve()}: scan id 'ann' is also the id of "
                                f"{(collections / 'renderpeople' / 'ann').resolve()}: rename one, or drop --bare-ids "
                                "to prefix ids with their folder's name")


def test_collections_whose_folders_share_a_name_or_nest_are_refused(collections, tmp_path):
    (tmp_path / "a" / "thuman").mkdir(parents=True)
    with pytest.raises(ScanError, match=r"has the same folder name as .*thuman: the scan ids would clash"):
        scans_in_roots(as_roots([collections / "thuman", tmp_path / "a" / "thuman"]))
    with pytest.raises(ScanError, match=r"ann: lies inside .*thuman, also given: give each folder once"):
        as_roots([collections / "thuman", collections / "thuman" / "ann"])


def test_the_command_line_takes_several_scans_and_hdri_folders(collections, tmp_path, capsys):
    out = tmp_path / "cli"
    assert dataprep_cli.main(["render", "--scans", str(collections / "renderpeople"), "--scans",
                              str(collections / "thuman"), "--hdri", str(collections / "sky_a"),
                              "--job", str(JOB), "--out", str(out), "--workers", "0", "--no-progress"]) == 0
    assert sorted(json.loads((out / "manifest.json").read_text())["inputs"]["scans"]) == [
        "renderpeople_ann", "thuman_ann", "thuman_bob"]
