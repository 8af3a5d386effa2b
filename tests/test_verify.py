"""verify_dataset finds what is wrong with a dataset, naming the shard; write_dataset_preview
draws one row per example."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dataprep.execute import run_job
from dataprep.exr import decode_example, encode_example
from dataprep.jobs import load_job
from dataprep.preview import label_band, tile_scale
from dataprep.shard_preview import sheet_size, write_dataset_preview
from dataprep.shards import file_sha256, iter_members, write_shard
from dataprep.synth import write_synth_inputs
from dataprep.verify import verify_dataset

ROOT = Path(__file__).resolve().parents[1]
SHARD = "shard-000000.tar"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("verify")
    scans, hdris = write_synth_inputs(base / "inputs")
    out = base / "dataset"
    summary = run_job(load_job(ROOT / "render_jobs" / "ci_tiny.toml"), scans, hdris, out, workers=0, progress=False)
    assert summary.ok and summary.examples == 2
    return out


@pytest.fixture
def dataset(rendered, tmp_path) -> Path:
    """A fresh copy of the rendered dataset that the test may damage."""
    return Path(shutil.copytree(rendered, tmp_path / "dataset"))


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def _save_manifest(out: Path, manifest: dict) -> None:
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))


def _naming(report, name: str) -> list[str]:
    return [p for p in report.problems if p.startswith(f"{name}: ")]


def test_good_dataset_passes(dataset):
    report = verify_dataset(dataset)
    assert report.ok, report.problems
    assert report.problems == [] and report.warnings == []
    assert (report.shards, report.examples) == (1, 2)


def test_truncated_shard(dataset):
    path = dataset / SHARD
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    report = verify_dataset(dataset)
    assert not report.ok
    problems = _naming(report, SHARD)
    assert any("size" in p and "manifest" in p for p in problems), report.problems
    assert any("truncated" in p or "corrupt" in p for p in problems), report.problems


def test_flipped_byte_is_a_sha_mismatch(dataset):
    path = dataset / SHARD
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x01
    path.write_bytes(bytes(data))
    report = verify_dataset(dataset)
    assert not report.ok
    assert any("sha256" in p for p in _naming(report, SHARD)), report.problems


def test_garbage_shard_does_not_raise(dataset):
    (dataset / SHARD).write_bytes(np.random.default_rng(0).bytes(5000))
    report = verify_dataset(dataset)
    assert not report.ok
    assert any("not a readable tar" in p or "corrupt" in p for p in _naming(report, SHARD)), report.problems


def test_missing_shard(dataset):
    (dataset / SHARD).unlink()
    report = verify_dataset(dataset)
    assert _naming(report, SHARD) == [f"{SHARD}: listed in the manifest but missing"]


def test_manifest_count_edited(dataset):
    manifest = _manifest(dataset)
    manifest["shards"][0]["count"] = 3
    _save_manifest(dataset, manifest)
    report = verify_dataset(dataset)
    assert any("count" in p for p in _naming(report, SHARD)), report.problems


def test_manifest_example_list_edited(dataset):
    manifest = _manifest(dataset)
    dropped = manifest["shards"][0]["examples"].pop()
    manifest["shards"][0]["count"] -= 1
    manifest["num_examples"] -= 1
    _save_manifest(dataset, manifest)
    report = verify_dataset(dataset)
    problems = _naming(report, SHARD)
    assert problems and len(problems) == len(report.problems), report.problems
    assert any("example keys differ" in p and dropped in p for p in problems), problems


def test_missing_or_broken_manifest(dataset):
    (dataset / "manifest.json").write_text("{not json")
    report = verify_dataset(dataset)
    assert report.problems[0].startswith("manifest.json: does not parse")
    (dataset / "manifest.json").unlink()
    report = verify_dataset(dataset)
    assert report.problems == ["manifest.json: missing"]
    assert report.examples == 2  # the shards on disk were still decoded and checked


def test_depth_back_in_front_of_depth_front(dataset):
    path = dataset / SHARD
    examples = dict(iter_members(path))
    key = sorted(examples)[0]
    layers = decode_example(examples[key]["exr"])
    rows, cols = np.nonzero(layers["mask"][..., 0] == 1)
    r, c = rows[len(rows) // 2], cols[len(cols) // 2]
    layers["depth_back"][r, c, 0] = layers["depth_front"][r, c, 0] - 0.1
    examples[key] = {**examples[key], "exr": encode_example(layers)}
    sha, size = write_shard(path, examples)
    assert file_sha256(path) == sha
    manifest = _manifest(dataset)
    manifest["shards"][0].update(sha256=sha, bytes=size)
    _save_manifest(dataset, manifest)

    report = verify_dataset(dataset)
    assert len(report.problems) == 1, report.problems  # only the value check fires
    assert report.problems[0].startswith(f"{SHARD}: {key}: depth_back < depth_front")
    assert f"first at ({r}, {c})" in report.problems[0]


def test_background_and_range_checks(dataset):
    path = dataset / SHARD
    examples = dict(iter_members(path))
    key = sorted(examples)[-1]
    layers = decode_example(examples[key]["exr"])
    mask = layers["mask"][..., 0]
    background = np.argwhere(mask == 0)[0]
    layers["albedo_front"][tuple(background)] = 0.5
    foreground = np.argwhere(mask == 1)[0]
    layers["normal_front"][tuple(foreground)] *= 2
    layers["rgb"][0, 0, 3] = np.nan
    examples[key] = {**examples[key], "exr": encode_example(layers)}
    sha, size = write_shard(path, examples)
    manifest = _manifest(dataset)
    manifest["shards"][0].update(sha256=sha, bytes=size)
    _save_manifest(dataset, manifest)
    assert [p.split(": ", 2)[2].split(" at ")[0] for p in verify_dataset(dataset).problems] == [
        "rgb is not finite"]
    layers["rgb"][0, 0, 3] = 0
    examples[key] = {**examples[key], "exr": encode_example(layers)}
    sha, size = write_shard(path, examples)
    manifest["shards"][0].update(sha256=sha, bytes=size)
    _save_manifest(dataset, manifest)
    problems = verify_dataset(dataset).problems
    assert all(p.startswith(f"{SHARD}: {key}: ") for p in problems), problems
    assert any("normal_front is not unit length" in p for p in problems), problems
    assert any("albedo_front is not background" in p for p in problems), problems


def test_stray_tar_and_partial_leftover(dataset):
    shutil.copy(dataset / SHARD, dataset / "shard-000099.tar")
    (dataset / f".{SHARD}.1234.partial").write_bytes(b"half a shard")
    report = verify_dataset(dataset)
    assert report.problems == ["shard-000099.tar: a tar in the dataset folder that the manifest does not list"]
    assert len(report.warnings) == 1 and report.warnings[0].startswith(f".{SHARD}.1234.partial: ")


def test_preview_rows_and_content(rendered, tmp_path):
    out = tmp_path / "sheet.png"
    keys = write_dataset_preview(rendered, out)
    assert keys == _manifest(rendered)["shards"][0]["examples"]
    resolution = _manifest(rendered)["job"]["image"]["resolution"]
    image = np.asarray(Image.open(out).convert("RGB"))
    assert (image.shape[1], image.shape[0]) == sheet_size(len(keys), resolution, resolution)
    side = resolution * tile_scale(resolution)
    band = label_band(side)   # the title band, then the first row's key band
    first_rgb = image[2 * band: 2 * band + side, :side]
    assert first_rgb.max() > 40, "the first row's RGB panel is black"

    one = write_dataset_preview(rendered / SHARD, tmp_path / "one.png", max_examples=1)
    assert one == keys[:1]
    assert Image.open(tmp_path / "one.png").size == sheet_size(1, resolution, resolution)
