"""model.data: the shard reader that feeds training (normalisation, seeding, splitting, errors)."""
import dataclasses
import itertools
import logging
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import parse_job
from dataprep.format.schema import observation_set
from dataprep.format.shards import iter_members, read_shard, write_shard
from dataprep.synth.procedural import write_synth_hdri, write_synth_person
from model import normalise
from model.config import Config
from model.data import (CorruptExampleError, ResolutionError, ShardDataset, brace_expand, expand_shards,
                        make_loader)

JOB = {"image": {"resolution": 32}, "camera": {"views_per_scan": 4, "yaw_jitter_deg": 0, "pitch_jitter_deg": 0},
       "render": {"spp": 4}, "points": {"surface": 256, "near_per_sigma": 128, "uniform": 64},
       "output": {"examples_per_shard": 2}}
DEPTH_SCALE = 0.25                         # observations.depth_scale_m (not 1, so a wrong scale shows)
RES, SURFACE, NEAR = 32, 100, 300          # near: 320 stored (2 sigmas x 128 + 64), so without replacement
STORED_NEAR = 2 * 128 + 64


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Two scans (one shard each, whole scans), 4 views each: 8 examples in 2 shards."""
    root = tmp_path_factory.mktemp("data")
    write_synth_person(root / "scans" / "a", seed=0)
    write_synth_person(root / "scans" / "b", seed=1)
    write_synth_hdri(root / "hdri" / "sky.exr", width=32)
    summary = run_job(parse_job(JOB), root / "scans", root / "hdri", root / "out", workers=0, progress=False)
    assert summary.ok and summary.examples == 8
    return root / "out"


def make(shards, **kw):
    args = dict(resolution=RES, depth_scale_m=DEPTH_SCALE, surface_points=SURFACE, near_points=NEAR, shuffle_buffer=0, seed=3)
    return ShardDataset(shards, **{**args, **kw})


def by_key(items) -> dict:
    out = {}
    for example in items:
        assert example["key"] not in out, f"{example['key']} seen twice"
        out[example["key"]] = example
    return out


def stored(dataset: Path) -> dict:
    return {ex.key: ex for shard in sorted(dataset.glob("shard-*.tar")) for ex in read_shard(shard)}


def test_expand_shards(dataset):
    shards = sorted(dataset.glob("shard-*.tar"))
    assert len(shards) == 2
    assert expand_shards(dataset) == shards
    assert expand_shards(str(dataset / "shard-*.tar")) == shards
    assert expand_shards(str(dataset / "shard-{000000..000001}.tar")) == shards
    assert expand_shards([shards[1], str(shards[0])]) == [shards[1], shards[0]]
    assert brace_expand("s-{08..10}-{a,b}") == ["s-08-a", "s-08-b", "s-09-a", "s-09-b", "s-10-a", "s-10-b"]
    for spec in (dataset / "nothing-*.tar", dataset / "records", str(dataset / "x-{0..3}.tar")):
        with pytest.raises(FileNotFoundError, match=str(spec).replace("{", r"\{").replace("*", r"\*")):
            expand_shards(spec)
    with pytest.raises(FileNotFoundError, match="missing"):
        expand_shards(str(dataset / "shard-{000000..000002}.tar"))


def test_example_tensors_ranges_and_shapes(dataset):
    examples = by_key(make(dataset))
    assert len(examples) == 8
    for key, ex in examples.items():
        assert ex["x0"].shape == (14, RES, RES) and ex["x0"].dtype == torch.float32
        assert ex["mask"].shape == (1, RES, RES) and ex["image"].shape == (3, RES, RES)
        assert ex["K"].shape == (3, 3) and ex["z_ref"].shape == ()
        for name in ("surface_xyz", "surface_normal", "surface_albedo"):
            assert ex[name].shape == (SURFACE, 3) and ex[name].dtype == torch.float32
        assert ex["near_xyz"].shape == ex["near_albedo"].shape == (NEAR, 3) and ex["near_inside"].shape == (NEAR,)
        assert ex["image"].min() >= -1 and ex["image"].max() <= 1
        half = torch.from_numpy(normalise.x0_half_range(DEPTH_SCALE)).view(14, 1, 1)
        assert (ex["x0"].abs() <= half).all()
        assert set(ex["mask"].unique().tolist()) == {0.0, 1.0}
        assert set(ex["near_inside"].unique().tolist()) <= {0.0, 1.0}
        for name in ("surface_albedo", "near_albedo"):
            assert ex[name].min() >= 0 and ex[name].max() <= 1
        assert torch.allclose(ex["surface_normal"].norm(dim=1), torch.ones(SURFACE), atol=1e-3)
        assert int(ex["skipped"]) == 0


def test_normalisation_inverts_and_background(dataset):
    raw = stored(dataset)
    for key, ex in by_key(make(dataset)).items():
        layers, meta = raw[key].layers, raw[key].meta
        fg = layers["mask"][..., 0] > 0
        assert fg.any() and (~fg).any()
        assert torch.equal(ex["mask"][0].bool(), torch.from_numpy(fg))
        back = normalise.denormalise_x0(ex["x0"].permute(1, 2, 0), ex["z_ref"], DEPTH_SCALE).numpy()
        np.testing.assert_allclose(back[fg], observation_set(layers)[fg], atol=1e-3, rtol=1e-3)
        assert (ex["x0"].permute(1, 2, 0)[torch.from_numpy(~fg)] == normalise.BACKGROUND).all()
        image = ex["image"].permute(1, 2, 0).numpy()
        assert (image[~fg] == -1).all()
        np.testing.assert_allclose(image[fg], normalise.tone_map(layers["rgb"][..., :3])[fg], atol=1e-6)
        np.testing.assert_array_equal(ex["K"].numpy(), np.asarray(meta["camera"]["K"], np.float32))
        # Points are kept as stored (camera frame, metres; albedo in [0, 1]): each row is a stored row.
        stored_xyz = raw[key].points["surface_xyz"]
        assert np.isin(ex["surface_xyz"][:, 0].numpy(), stored_xyz[:, 0]).all()


def test_reference_depth_is_the_camera_distance_at_yaw_zero(dataset):
    raw = stored(dataset)
    examples = by_key(make(dataset))
    for key in ("a_v000", "b_v000"):
        meta = raw[key].meta
        assert meta["view"]["yaw_deg"] == 0 and meta["view"]["pitch_deg"] == 0
        pose = np.asarray(meta["camera"]["cam_to_world"])
        centre, forward = pose[:3, 3], pose[:3, 2]
        distance = np.linalg.norm(centre)
        np.testing.assert_allclose(forward, -centre / distance, atol=1e-9)   # looks at the origin
        assert centre[2] > 0 and abs(centre[0]) < 1e-9                       # on +Z (the front)
        assert float(examples[key]["z_ref"]) == pytest.approx(distance, rel=1e-6)


@pytest.mark.filterwarnings("ignore:This DataLoader will create")
def test_point_subsampling_is_deterministic_whatever_the_workers(dataset):
    def run(num_workers, **kw):
        ds = make(dataset, **kw)
        loader = DataLoader(ds, batch_size=None, num_workers=num_workers)
        return by_key(loader)

    reference = run(0)
    assert len(reference) == 8
    for other in (run(0), run(2), run(3, shuffle_buffer=4), run(0, shuffle_buffer=5)):
        assert other.keys() == reference.keys()
        for key, ex in reference.items():
            for name, value in ex.items():
                if name != "key":
                    assert torch.equal(value, other[key][name]), (key, name)
    # Points: without replacement (distinct rows), and they change with the epoch and the seed.
    ex = reference["a_v000"]
    assert len(torch.unique(ex["near_xyz"], dim=0)) == NEAR
    assert not torch.equal(ex["near_xyz"], by_key(make(dataset, epoch=1))["a_v000"]["near_xyz"])
    assert not torch.equal(ex["near_xyz"], by_key(make(dataset, seed=4))["a_v000"]["near_xyz"])
    # More points than stored: with replacement; 0: every stored point in order.
    many = by_key(make(dataset, near_points=2 * STORED_NEAR, surface_points=0))["a_v000"]
    assert many["near_xyz"].shape == (2 * STORED_NEAR, 3)
    np.testing.assert_array_equal(many["surface_xyz"].numpy(), stored(dataset)["a_v000"].points["surface_xyz"])


def test_set_epoch_reshuffles_deterministically(dataset):
    ds = make(dataset, shuffle_buffer=8)
    order0 = [e["key"] for e in ds]
    assert order0 == [e["key"] for e in ds]
    ds.set_epoch(1)
    order1 = [e["key"] for e in ds]
    assert sorted(order1) == sorted(order0)
    assert order1 != order0


def shard_of(dataset):
    return {key: shard.name for shard in sorted(dataset.glob("shard-*.tar")) for key, _ in iter_members(shard)}


def test_rank_split_disjoint_shards_covering_all(dataset):
    owner = shard_of(dataset)
    seen = []
    for rank in range(2):
        keys = [e["key"] for e in make(dataset, rank=rank, world_size=2)]
        seen.append({owner[k] for k in keys})
        assert len(keys) == 4   # one whole shard (scan) per rank
    assert seen[0].isdisjoint(seen[1]) and seen[0] | seen[1] == set(owner.values())
    # Workers inside a rank split the same way: rank 0 of 2 with 2 workers = streams 0 and 1 of 4:
    # fewer shards than streams, so examples are split by index; still disjoint and complete.
    keys = []
    for rank in range(2):
        loader = DataLoader(make(dataset, rank=rank, world_size=2), batch_size=None, num_workers=2)
        keys += [e["key"] for e in loader]
    assert sorted(keys) == sorted(owner)
    keys = [[e["key"] for e in make(dataset, rank=r, world_size=3)] for r in range(3)]
    assert sorted(sum(keys, [])) == sorted(owner) and sorted(map(len, keys)) == [2, 3, 3]


def test_resolution_mismatch_names_shard_key_and_sizes(dataset):
    for skip in (False, True):
        with pytest.raises(ResolutionError) as info:
            next(iter(make(dataset, resolution=64, skip_corrupt=skip)))
        message = str(info.value)
        assert "shard-00000" in message and "32x32" in message and "64x64" in message
        assert "_v00" in message


def truncated_copy(dataset, folder: Path) -> Path:
    """shard-000001.tar cut in the middle of its third example's EXR data."""
    folder.mkdir()
    source = dataset / "shard-000001.tar"
    with tarfile.open(source) as tar:
        member = [m for m in tar.getmembers() if m.name.endswith(".exr")][2]
    cut = folder / "shard-000001.tar"
    cut.write_bytes(source.read_bytes()[:member.offset_data + member.size // 2])
    shutil.copy(dataset / "shard-000000.tar", folder / "shard-000000.tar")
    return cut


def test_truncated_shard_raises_or_is_skipped_and_counted(dataset, tmp_path, caplog):
    cut = truncated_copy(dataset, tmp_path / "cut")
    with pytest.raises(CorruptExampleError, match=str(cut)) as info:
        list(make(tmp_path / "cut"))
    assert info.value.shard == cut and "b_v001" in str(info.value)  # after the last complete example
    ds = make(tmp_path / "cut", skip_corrupt=True)
    with caplog.at_level(logging.WARNING, logger="model.data"):
        keys = [e["key"] for e in ds]
    assert sorted(keys) == ["a_v000", "a_v001", "a_v002", "a_v003", "b_v000", "b_v001"]
    assert ds.skipped == 1 and str(cut) in caplog.text


def _refused_then_skipped(folder, bad_key: str, phrase: str) -> None:
    """The loader refuses `bad_key` of the one-shard dataset in `folder` (a_v000..a_v003) naming it
    and the shard; with skip_corrupt it yields the other three and counts one skip."""
    with pytest.raises(CorruptExampleError, match=phrase) as info:
        list(make(folder))
    assert info.value.key == bad_key and "shard-000000.tar" in str(info.value)
    ds = make(folder, skip_corrupt=True)
    examples = list(ds)
    assert [e["key"] for e in examples] == [k for k in ("a_v000", "a_v001", "a_v002", "a_v003") if k != bad_key]
    assert ds.skipped == 1 and sum(int(e["skipped"]) for e in examples) == 1


def test_corrupt_example_names_shard_and_key_and_is_skipped(dataset, tmp_path):
    folder = tmp_path / "bad"
    folder.mkdir()
    members = dict(iter_members(dataset / "shard-000000.tar"))
    members["a_v001"]["exr"] = members["a_v001"]["exr"][:100]
    write_shard(folder / "shard-000000.tar", members)
    _refused_then_skipped(folder, "a_v001", "a_v001")
    # Counted in worker processes too, through the `skipped` field of the stream's next example
    # (one shard, two workers: the example split, worker 1 reads a_v001 then a_v003).
    loader = DataLoader(make(folder, skip_corrupt=True), batch_size=None, num_workers=2)
    assert sum(int(e["skipped"]) for e in loader) == 1


def test_resample_is_endless(dataset):
    ds = make(dataset, resample=True, shuffle_buffer=3)
    examples = list(itertools.islice(ds, 20))
    keys = [e["key"] for e in examples]
    assert len(keys) == 20 and set(keys) <= set(shard_of(dataset))
    assert keys == [e["key"] for e in itertools.islice(make(dataset, resample=True, shuffle_buffer=3), 20)]
    # A repeated example draws fresh points on each visit.
    repeated = max(set(keys), key=keys.count)
    repeats = [e for e in examples if e["key"] == repeated]
    assert len(repeats) > 1
    assert not torch.equal(repeats[0]["near_xyz"], repeats[1]["near_xyz"])


def test_make_loader_batches(dataset):
    cfg = Config()
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, resolution=RES),
                              loss=dataclasses.replace(cfg.loss, surface_points=SURFACE, near_points=NEAR),
                              train=dataclasses.replace(cfg.train, batch_size=3, shuffle_buffer=4))
    batches = list(make_loader(dataset, cfg))
    assert len(batches) == 2   # 8 examples, drop_last
    batch = batches[0]
    assert batch["x0"].shape == (3, 14, RES, RES) and batch["image"].shape == (3, 3, RES, RES)
    assert batch["K"].shape == (3, 3, 3) and batch["z_ref"].shape == (3,)
    assert batch["near_inside"].shape == (3, NEAR) and batch["surface_xyz"].shape == (3, SURFACE, 3)
    assert isinstance(batch["key"], list) and len(batch["key"]) == 3 and all(isinstance(k, str) for k in batch["key"])


def _one_changed(dataset: Path, folder: Path, key: str, ext: str, change) -> Path:
    """shard-000000.tar with member ``key.ext`` replaced by change(its bytes), in ``folder``."""
    folder.mkdir()
    members = dict(iter_members(dataset / "shard-000000.tar"))
    members[key] = {**members[key], ext: change(members[key][ext])}
    write_shard(folder / "shard-000000.tar", members)
    return folder


def _camera_edit(edit):
    def change(data: bytes) -> bytes:
        import json
        meta = json.loads(data)
        edit(meta["camera"])
        return json.dumps(meta).encode()
    return change


# (what to change in the camera record, the phrase the refusal must hold)
CAMERA_FAULTS = {
    "nan_K": (lambda c: c["K"][1].__setitem__(2, float("nan")), "camera K is not finite"),
    "inf_K": (lambda c: c["K"][0].__setitem__(0, float("inf")), "camera K is not finite"),
    "nan_pose": (lambda c: c["cam_to_world"][0].__setitem__(0, float("nan")), "cam_to_world is not finite"),
    "inf_pose": (lambda c: c["cam_to_world"][2].__setitem__(3, -float("inf")), "cam_to_world is not finite"),
    "scaled_pose": (lambda c: c.__setitem__("cam_to_world", (np.diag([2.0, 2.0, 2.0, 1.0]) @ np.asarray(
        c["cam_to_world"])).tolist()), "is not rigid"),
    "sheared_pose": (lambda c: c["cam_to_world"][0].__setitem__(1, c["cam_to_world"][0][1] + 1e-3), "is not rigid"),
    "mirrored_pose": (lambda c: c.__setitem__("cam_to_world", (np.asarray(c["cam_to_world"]) @ np.diag(
        [1.0, -1.0, 1.0, 1.0])).tolist()), "is not rigid"),
    "projective_row": (lambda c: c["cam_to_world"][3].__setitem__(2, 0.1), "last row"),
    "zero_focal": (lambda c: c["K"][0].__setitem__(0, 0.0), "focal lengths"),
    "negative_focal": (lambda c: c["K"][1].__setitem__(1, -c["K"][1][1]), "focal lengths"),
    "no_camera": (lambda c: c.clear(), "camera K has shape"),
}


@pytest.mark.parametrize("fault", sorted(CAMERA_FAULTS))
def test_bad_camera_is_refused_or_skipped_and_counted(dataset, tmp_path, fault):
    edit, phrase = CAMERA_FAULTS[fault]
    folder = _one_changed(dataset, tmp_path / "bad", "a_v002", "json", _camera_edit(edit))
    _refused_then_skipped(folder, "a_v002", phrase)


def test_a_pose_rounded_to_float32_is_still_rigid(dataset, tmp_path):
    edit = lambda c: c.__setitem__("cam_to_world", np.asarray(c["cam_to_world"], np.float32).tolist())  # noqa: E731
    folder = _one_changed(dataset, tmp_path / "f32", "a_v002", "json", _camera_edit(edit))
    assert [e["key"] for e in make(folder)] == ["a_v000", "a_v001", "a_v002", "a_v003"]


def _exr_edit(edit):
    def change(data: bytes) -> bytes:
        from dataprep.format.exr import decode_example, encode_example
        layers = decode_example(data)
        edit(layers)
        return encode_example(layers)
    return change


def test_nan_or_inf_in_a_layer_is_refused(dataset, tmp_path):
    """The format allows neither anywhere, background pixels included (normalise_x0 would clip an
    inf into range and carry a NaN into training)."""
    def at(value, layer, where):
        def edit(layers):
            rows, cols = np.nonzero(layers["mask"][..., 0] == where)
            layers[layer][rows[0], cols[0], 0] = value
        return edit

    for value, layer, where in ((np.nan, "depth_back", 1), (np.inf, "normal_front", 1), (np.nan, "rgb", 1),
                                (-np.inf, "albedo_back", 0), (np.nan, "mask", 0)):
        folder = _one_changed(dataset, tmp_path / f"{layer}{value}{where}", "a_v001", "exr",
                              _exr_edit(at(value, layer, where)))
        with pytest.raises(CorruptExampleError, match=rf"layers \['{layer}'\] hold NaN or inf") as info:
            list(make(folder))
        assert info.value.key == "a_v001"
        ds = make(folder, skip_corrupt=True)
        assert [e["key"] for e in ds] == ["a_v000", "a_v002", "a_v003"] and ds.skipped == 1


def test_nan_points_are_refused(dataset, tmp_path):
    from dataprep.format.shards import decode_npz, encode_npz

    def change(data: bytes) -> bytes:
        arrays = decode_npz(data)
        arrays["near_xyz"][:, 1] = np.nan          # every row, so any subsample meets one
        return encode_npz(arrays)
    folder = _one_changed(dataset, tmp_path / "points", "a_v003", "npz", change)
    with pytest.raises(CorruptExampleError, match="near_xyz") as info:
        list(make(folder))
    assert info.value.key == "a_v003"


def test_malformed_members_never_escape_skip_corrupt(dataset, tmp_path):
    """Bytes the readers refuse (deep JSON: RecursionError in json; an npz whose header claims more
    than its data; a JSON that is no object) are skipped and counted like any corrupt example."""
    import io
    import zipfile

    def lying_npz(data: bytes) -> bytes:
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w") as archive:
            header = io.BytesIO()
            np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False,
                                                          "shape": (1 << 40, 3)})
            archive.writestr("surface_xyz.npy", header.getvalue() + bytes(64))
        return buffer.getvalue()

    cases = {"json": lambda data: b"[" * 100_000 + b"]" * 100_000, "npz": lying_npz}
    for ext, change in cases.items():
        folder = _one_changed(dataset, tmp_path / ext, "a_v000", ext, change)
        with pytest.raises(CorruptExampleError, match="a_v000"):
            list(make(folder))
        ds = make(folder, skip_corrupt=True)
        assert [e["key"] for e in ds] == ["a_v001", "a_v002", "a_v003"] and ds.skipped == 1
    folder = _one_changed(dataset, tmp_path / "list", "a_v000", "json", lambda data: b"[1, 2]")
    with pytest.raises(CorruptExampleError, match="not a JSON object"):
        list(make(folder))
