"""The command lines, run in-process: `dataprep synth`, `dataprep view`, `dataprep demo` and
`model inspect`, on the synthetic person at a tiny resolution, and their exit code 2 on bad input."""
import contextlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dataprep import cli as dataprep_cli
from pipeline import cli as pipeline_cli
from dataprep.format.exr import read_example
from dataprep.synth.procedural import HEIGHT_M
from model import cli as model_cli

RESOLUTION, SPP, BASE_SEED, FOV_DEG = 32, 4, 5, 30.0
LAYER_NAMES = ("rgb", "mask", "albedo_front", "albedo_back", "normal_front", "normal_back",
               "depth_front", "depth_back")


def run_captured(main, argv):
    """(exit code, stdout, stderr) of a CLI main run in-process (for module-scoped fixtures,
    where capsys is not available)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def synth_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    return root, *run_captured(dataprep_cli.main, ["synth", "--out", str(root)])


@pytest.fixture(scope="module")
def synth_root(synth_run) -> Path:
    root, code, _, err = synth_run
    assert code == 0, err
    return root


@pytest.fixture(scope="module")
def views(synth_root, tmp_path_factory):
    """Two views of the synthetic person under the synthetic sky: (out folder, rc, stdout, stderr)."""
    out = tmp_path_factory.mktemp("views") / "v"
    argv = ["view", "--scan", str(synth_root / "scans" / "synth_person"),
            "--hdri", str(synth_root / "hdri" / "synth_sky.exr"), "--out", str(out),
            "--resolution", str(RESOLUTION), "--spp", str(SPP), "--views", "2", "--seed", str(BASE_SEED)]
    return out, *run_captured(dataprep_cli.main, argv)


@pytest.fixture(scope="module")
def metadata(views) -> list[dict]:
    out, code, _, err = views
    assert code == 0, err
    return [json.loads((out / f"synth_person_v{k:03d}.json").read_text()) for k in range(2)]


# ------------------------------------------------------------------------------- good input

def test_synth_writes_the_person_and_the_hdri(synth_run):
    root, code, out, err = synth_run
    assert code == 0 and err == ""
    assert out.strip() == f"wrote {root / 'scans'} and {root / 'hdri'}"
    person = root / "scans" / "synth_person"
    assert sorted(p.name for p in person.iterdir()) == ["albedo.png", "synth_person.mtl", "synth_person.obj"]
    assert [p.name for p in (root / "hdri").iterdir()] == ["synth_sky.exr"]


def test_view_writes_exr_json_png_per_view_and_reports_timings(views):
    out, code, stdout, err = views
    assert code == 0, err
    expected = sorted(f"synth_person_v{k:03d}.{ext}" for k in range(2) for ext in ("exr", "json", "png"))
    assert sorted(p.name for p in out.iterdir()) == expected
    report = json.loads(stdout)
    assert report["out"] == str(out) and report["views"] == 2
    assert {"scene_load", "geometry_maps", "shaded_rgb", "exr_write"} <= set(report["seconds_per_call"])
    assert all(seconds >= 0 for seconds in report["seconds_per_call"].values())


def test_view_metadata_has_the_documented_keys(metadata):
    for k, meta in enumerate(metadata):
        assert meta["schema_version"] == "1.0"
        assert meta["example_id"] == f"synth_person_v{k:03d}"
        assert {"schema_version", "example_id", "camera", "scan", "hdri", "seed", "render",
                "background", "software"} <= set(meta)
        camera = meta["camera"]
        assert camera["model"] == "perspective"
        assert camera["width"] == camera["height"] == RESOLUTION
        fx = (RESOLUTION / 2) / np.tan(np.radians(FOV_DEG) / 2)       # --fov is horizontal, edge to edge
        c = (RESOLUTION - 1) / 2                                        # pixel centres at integers
        np.testing.assert_allclose(camera["K"], [[fx, 0, c], [0, fx, c], [0, 0, 1]])
        cam_to_world = np.array(camera["cam_to_world"])
        assert cam_to_world.shape == (4, 4)
        np.testing.assert_allclose(cam_to_world[3], [0, 0, 0, 1])
        np.testing.assert_allclose(cam_to_world[:3, :3] @ cam_to_world[:3, :3].T, np.eye(3), atol=1e-12)
        assert meta["render"]["spp"] == SPP
        assert {"python", "mitsuba_variant", "mitsuba", "drjit", "numpy", "OpenEXR"} <= set(meta["software"])
        assert meta["software"]["mitsuba_variant"].endswith("_rgb")


def test_views_are_evenly_spaced_in_yaw_and_look_at_the_origin(metadata):
    assert [meta["view"]["yaw_deg"] for meta in metadata] == [0.0, 180.0]
    front, back = (np.array(meta["camera"]["cam_to_world"]) for meta in metadata)
    # Yaw 0: camera on +Z looking along -Z at the person's front; yaw 180: on -Z.
    assert front[2, 3] > 1.0 and back[2, 3] < -1.0
    np.testing.assert_allclose(front[:3, 3], -back[:3, 3], atol=1e-9)
    np.testing.assert_allclose(front[:3, 2], -front[:3, 3] / np.linalg.norm(front[:3, 3]), atol=1e-12)


def test_the_two_views_have_seeds_base_and_base_plus_one(metadata):
    assert [meta["seed"] for meta in metadata] == [BASE_SEED, BASE_SEED + 1]


def test_scan_metadata_records_the_canonical_transform(metadata):
    scan = metadata[0]["scan"]
    assert scan["id"] == "synth_person" and Path(scan["source"]).name == "synth_person.obj"
    # The synthetic person is already metric, +Y up, facing +Z, feet at y = 0: canonicalisation
    # only centres its bounding box, so the feet move from y = 0 to y = -HEIGHT_M / 2.
    matrix = np.array(scan["canonical_from_source"])
    np.testing.assert_allclose(matrix[:3, :3], np.eye(3))
    assert matrix[1, 3] == pytest.approx(-HEIGHT_M / 2)
    np.testing.assert_allclose(matrix[3], [0, 0, 0, 1])
    assert scan["faces"] > 1000 and scan["vertices"] > 1000
    assert any(note.startswith("canonical:") and "unit m (auto)" in note for note in scan["notes"])


def test_hdri_metadata_records_the_exposure(metadata):
    hdri = metadata[0]["hdri"]
    assert hdri["id"] == "synth_sky" and Path(hdri["source"]).name == "synth_sky.exr"
    assert hdri["ev"] == 0.0 and hdri["rotation_deg"] == 0.0
    assert hdri["normalisation"] == pytest.approx(1 / hdri["mean_luminance"])
    assert hdri["scale"] == pytest.approx(hdri["normalisation"])      # scale = normalisation * 2**ev


def test_model_inspect_prints_every_layer_and_the_14_channel_observation_set(views, capsys):
    out, code, _, err = views
    assert code == 0, err
    exr = out / "synth_person_v000.exr"
    layers = read_example(exr)
    foreground = int((layers["mask"][..., 0] > 0).sum())
    assert 0 < foreground < RESOLUTION * RESOLUTION
    assert (layers["depth_back"][..., 0] >= layers["depth_front"][..., 0]).all()

    assert model_cli.main(["inspect", str(exr)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"{exr}: {RESOLUTION}x{RESOLUTION}, {foreground} foreground pixels"
    assert [line.split()[0] for line in lines[1:9]] == list(LAYER_NAMES)
    assert lines[9].strip() == f"observation set x0: ({RESOLUTION}, {RESOLUTION}, 14) (14 channels)"


def test_demo_renders_verifies_and_previews_a_dataset(tmp_path, capsys):
    out = tmp_path / "demo"
    job = Path(__file__).resolve().parents[1] / "render_jobs" / "ci_tiny.toml"
    assert pipeline_cli.main(["demo", "--out", str(out), "--job", str(job), "--train-steps", "0"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert (out / "inputs" / "scans" / "synth_person" / "synth_person.obj").is_file()
    assert (out / "inputs" / "hdri" / "synth_sky.exr").is_file()
    assert (out / "dataset" / "manifest.json").is_file() and (out / "preview.png").is_file()
    assert report["examples"] == 2 and report["verify_problems"] == 0
    assert report["previewed"] == ["synth_person_v000", "synth_person_v001"]


@pytest.mark.slow
def test_demo_with_training_samples_from_its_checkpoint(tmp_path, capsys):
    """The README's main command end to end (its default job; 2 training steps instead of 50):
    render, verify, train, then sample 3 humans from the checkpoint."""
    out = tmp_path / "demo"
    assert pipeline_cli.main(["demo", "--out", str(out), "--train-steps", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["verify_problems"] == 0 and report["training"]["steps"] == 2
    assert report["sampling"]["key"] == report["previewed"][0]
    assert (out / "samples" / "summary.json").is_file() and (out / "samples" / "sample_02.exr").is_file()


# -------------------------------------------------------------------------------- bad input

def test_view_of_a_missing_scan_exits_2_naming_the_path(tmp_path, capsys):
    missing = tmp_path / "nowhere" / "person.obj"
    out = tmp_path / "out"
    assert dataprep_cli.main(["view", "--scan", str(missing), "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert captured.err.strip() == f"dataprep: {missing}: no such file or folder"
    assert captured.out == "" and not out.exists()


def test_view_of_a_folder_with_two_meshes_exits_2_listing_both(synth_root, tmp_path, capsys):
    folder = tmp_path / "two"
    shutil.copytree(synth_root / "scans" / "synth_person", folder)
    shutil.copy(folder / "synth_person.obj", folder / "other.obj")
    assert dataprep_cli.main(["view", "--scan", str(folder), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"dataprep: {folder}: ambiguous: several meshes (other.obj, synth_person.obj)")
    assert 'mesh = "..." in scan.toml' in err


def test_view_with_a_corrupt_hdri_exits_2_naming_it(synth_root, tmp_path, capsys):
    corrupt = tmp_path / "corrupt_sky.exr"
    corrupt.write_bytes((synth_root / "hdri" / "synth_sky.exr").read_bytes()[:300])
    out = tmp_path / "out"
    argv = ["view", "--scan", str(synth_root / "scans" / "synth_person"), "--hdri", str(corrupt),
            "--out", str(out), "--resolution", "8", "--spp", "1", "--views", "1"]
    assert dataprep_cli.main(argv) == 2
    assert capsys.readouterr().err.startswith(f"dataprep: {corrupt}: unreadable HDRI")
    assert not out.exists()


def test_model_inspect_of_a_truncated_exr_exits_2_naming_it(views, tmp_path, capsys):
    out, code, _, err = views
    assert code == 0, err
    truncated = tmp_path / "truncated.exr"
    truncated.write_bytes((out / "synth_person_v000.exr").read_bytes()[:2000])
    assert model_cli.main(["inspect", str(truncated)]) == 2
    assert capsys.readouterr().err.startswith(f"model: {truncated}: not a readable EXR")


def test_model_inspect_of_an_exr_without_schema_channels_exits_2(synth_root, capsys):
    sky = synth_root / "hdri" / "synth_sky.exr"                 # a plain RGB EXR, not an example
    assert model_cli.main(["inspect", str(sky)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"model: {sky}: no channel of the dataprep schema found (['B', 'G', 'R'])")


def test_usage_errors_exit_2_through_argparse(capsys):
    with pytest.raises(SystemExit) as exit_info:
        dataprep_cli.main(["view", "--out", "x"])                   # --scan is required
    assert exit_info.value.code == 2
    assert "the following arguments are required: --scan" in capsys.readouterr().err


# ------------------------------------------------------------------ render, verify, preview

ROOT = Path(__file__).resolve().parents[1]
CI_TINY = ROOT / "render_jobs" / "ci_tiny.toml"


@pytest.fixture(scope="module")
def rendered(synth_root, tmp_path_factory):
    """`dataprep render` of render_jobs/ci_tiny.toml on the synthetic person, in-process
    (--workers 0): (dataset folder, argv, rc, stdout, stderr)."""
    out = tmp_path_factory.mktemp("render") / "dataset"
    argv = ["render", "--scans", str(synth_root / "scans"), "--hdri", str(synth_root / "hdri"),
            "--job", str(CI_TINY), "--out", str(out), "--workers", "0", "--no-progress"]
    return out, argv, *run_captured(dataprep_cli.main, argv)


@pytest.fixture(scope="module")
def dataset(rendered) -> Path:
    out, _, code, _, err = rendered
    assert code == 0, err
    return out


def test_render_writes_shard_records_job_and_manifest_and_exits_0(rendered):
    out, _, code, stdout, err = rendered
    assert code == 0 and err == ""
    summary = json.loads(stdout)
    assert summary["out"] == str(out) and summary["manifest"] == str(out / "manifest.json")
    assert summary["examples"] == 2 and summary["rendered_shards"] == 1 and summary["skipped_shards"] == 0
    assert summary["failures"] == 0 and summary["broken_shards"] == []
    assert set(summary["seconds_per_stage"]) == {"load", "rgb", "geometry", "points", "write"}
    assert sorted(p.name for p in out.iterdir()) == [".dataprep.jobs.lock", "hdri_checks.json", "job.json", "manifest.json",
                                                     "records", "shard-000000.tar"]
    assert [p.name for p in (out / "records").iterdir()] == ["shard-000000.json"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["num_examples"] == 2
    assert [s["examples"] for s in manifest["shards"]] == [["synth_person_v000", "synth_person_v001"]]


def test_render_rerun_skips_the_finished_shard(rendered):
    out, argv, code, _, err = rendered
    assert code == 0, err
    before = (out / "shard-000000.tar").read_bytes()
    code, stdout, err = run_captured(dataprep_cli.main, argv)
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["skipped_shards"] == 1 and summary["rendered_shards"] == 0 and summary["examples"] == 2
    assert (out / "shard-000000.tar").read_bytes() == before


def test_verify_exits_0_on_a_good_dataset(dataset, capsys):
    assert dataprep_cli.main(["verify", str(dataset)]) == 0
    assert capsys.readouterr().out.strip() == f"{dataset}: 1 shards, 2 examples, 0 problems, 0 warnings"


def test_verify_exits_1_naming_a_deleted_shard(dataset, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    (broken / "shard-000000.tar").unlink()
    assert dataprep_cli.main(["verify", str(broken)]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert "problem: shard-000000.tar: listed in the manifest but missing" in lines
    assert lines[-1] == f"{broken}: 0 shards, 0 examples, 1 problems, 0 warnings"


def test_preview_writes_the_contact_sheet_png(dataset, tmp_path, capsys):
    from PIL import Image
    from dataprep.checks.shard_preview import sheet_size

    png = tmp_path / "sheets" / "preview.png"
    assert dataprep_cli.main(["preview", str(dataset), "--out", str(png), "--max-examples", "1"]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {png} (1 examples: synth_person_v000)"
    with Image.open(png) as image:
        assert image.format == "PNG" and image.size == sheet_size(1, 32, 32)


def test_render_with_an_unknown_job_key_exits_2_naming_file_and_key(synth_root, tmp_path, capsys):
    job = tmp_path / "typo.toml"
    job.write_text("[camera]\nview_per_scan = 4\n")
    out = tmp_path / "out"
    argv = ["render", "--scans", str(synth_root / "scans"), "--job", str(job), "--out", str(out), "--no-progress"]
    assert dataprep_cli.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"dataprep: {job}: [camera] view_per_scan: unknown key (known: ")
    assert captured.out == "" and not out.exists()


def test_render_task_index_without_num_tasks_exits_2(synth_root, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["render", "--scans", str(synth_root / "scans"), "--out", str(out), "--task-index", "0"]
    assert dataprep_cli.main(argv) == 2
    assert capsys.readouterr().err.strip() == "dataprep: --task-index and --num-tasks go together"
    assert not out.exists()


def test_merge_manifests_without_slice_manifests_exits_2(dataset, capsys):
    assert dataprep_cli.main(["merge-manifests", str(dataset)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"dataprep: {dataset}: no slice manifests (manifest.slice-*-of-*.json)")
