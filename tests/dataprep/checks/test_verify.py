"""verify_dataset finds what is wrong with a dataset, naming the shard; write_dataset_preview
draws one row per example."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dataprep.jobs.execute import run_job
from dataprep.format.exr import decode_example, encode_example
from dataprep.jobs.spec import load_job
from dataprep.format.preview import label_band, tile_scale
from dataprep.checks.shard_preview import sheet_size, write_dataset_preview
from dataprep.format.shards import file_sha256, iter_members, write_shard
from dataprep.synth.procedural import write_synth_inputs
from dataprep.checks.verify import verify_dataset

ROOT = Path(__file__).resolve().parents[3]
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


def _rewrite(dataset: Path, examples: dict) -> None:
    """Write the shard and make the manifest's size and sha256 match, so only content checks fire."""
    sha, size = write_shard(dataset / SHARD, examples)
    manifest = _manifest(dataset)
    manifest["shards"][0].update(sha256=sha, bytes=size)
    _save_manifest(dataset, manifest)


# (what to change in the camera record, the phrase verify's problem must hold)
CAMERA_FAULTS = {
    "nan_K": (lambda c: c["K"][0].__setitem__(2, float("nan")), "camera K is not finite"),
    "inf_pose": (lambda c: c["cam_to_world"][1].__setitem__(3, float("inf")), "camera cam_to_world is not finite"),
    "scaled_pose": (lambda c: c.__setitem__("cam_to_world", (np.diag([1.01, 1.01, 1.01, 1.0]) @ np.asarray(
        c["cam_to_world"])).tolist()), "cam_to_world is not rigid"),
    "mirrored_pose": (lambda c: c.__setitem__("cam_to_world", (np.asarray(c["cam_to_world"]) @ np.diag(
        [-1.0, 1, 1, 1])).tolist()), "cam_to_world is not rigid"),
    "bottom_row": (lambda c: c["cam_to_world"][3].__setitem__(0, 0.5), "cam_to_world's last row"),
    "zero_focal": (lambda c: c["K"][1].__setitem__(1, 0.0), "focal lengths"),
    "negative_focal": (lambda c: c["K"][0].__setitem__(0, -c["K"][0][0]), "focal lengths"),
    "ragged_K": (lambda c: c.__setitem__("K", [[1, 0], [0, 1, 2]]), "camera K is not a 3x3 array"),
    "beyond_float32": (lambda c: c["K"][0].__setitem__(0, 1e300), "camera K is not finite"),
}


@pytest.mark.parametrize("fault", sorted(CAMERA_FAULTS))
def test_camera_problems_are_reported(dataset, fault):
    edit, phrase = CAMERA_FAULTS[fault]
    examples = dict(iter_members(dataset / SHARD))
    key = sorted(examples)[1]
    meta = json.loads(examples[key]["json"])
    edit(meta["camera"])
    examples[key] = {**examples[key], "json": json.dumps(meta).encode()}
    _rewrite(dataset, examples)
    report = verify_dataset(dataset)
    assert len(report.problems) == 1, report.problems
    assert report.problems[0].startswith(f"{SHARD}: {key}: JSON camera") and phrase in report.problems[0], \
        report.problems


def test_rendered_cameras_pass_the_camera_checks(rendered):
    from dataprep.format.shards import camera_problems
    for _, members in iter_members(rendered / SHARD):
        assert camera_problems(json.loads(members["json"])["camera"]) == []


def test_malformed_members_are_problems_naming_the_member(dataset):
    """What the bounded readers refuse reaches the report with the shard, key and member; the
    example's other members are still checked."""
    examples = dict(iter_members(dataset / SHARD))
    first, second = sorted(examples)
    examples[first] = {**examples[first], "json": b"[" * 100_000 + b"]" * 100_000}
    examples[second] = {**examples[second], "npz": b"PK\x05\x06" + bytes(18)}   # an empty zip: no arrays
    _rewrite(dataset, examples)
    problems = verify_dataset(dataset).problems
    assert any(p.startswith(f"{SHARD}: {first}: {first}.json: nested too deeply") for p in problems), problems
    assert any(p.startswith(f"{SHARD}: {second}: npz lacks arrays") for p in problems), problems
    assert all(p.startswith(f"{SHARD}: ") for p in problems), problems


def test_manifest_size_bounds_what_is_read(dataset):
    """A shard longer than the size the manifest records is read only as far as the manifest says."""
    import tarfile
    data = (dataset / SHARD).read_bytes()
    manifest = _manifest(dataset)
    with tarfile.open(dataset / SHARD) as tar:
        last = tar.getmembers()[-1]
    manifest["shards"][0]["bytes"] = last.offset_data + last.size - 1   # cuts the last member short
    _save_manifest(dataset, manifest)
    report = verify_dataset(dataset)
    assert any(p.startswith(f"{SHARD}: member {last.name!r} is truncated") for p in report.problems), report.problems
    assert any(f"size {len(data)} bytes, the manifest says" in p for p in report.problems), report.problems


def test_any_manifest_bytes_are_problems_not_exceptions(dataset):
    manifest = _manifest(dataset)
    (dataset / "manifest.json").write_bytes(b"[" * 100_000 + b"]" * 100_000)
    report = verify_dataset(dataset)
    assert report.problems[0].startswith("manifest.json: does not parse (RecursionError"), report.problems
    manifest["failures"] = [{"examples": 5}, {"examples": [[1], {"a": 1}, "x"]}, 3]
    manifest["shards"][0]["bytes"] = "12"
    _save_manifest(dataset, manifest)
    report = verify_dataset(dataset)
    assert all(p.startswith((f"{SHARD}: ", "manifest.json: ")) for p in report.problems), report.problems
    assert any("manifest says 12" in p for p in report.problems), report.problems
    assert report.examples == 2
