"""The paper's observation-set ablations (model/configs/ablation_*.toml): each config loads on the
paper preset, and the same switches on the tiny config train for a few steps on rendered shards,
diffuse only their channels (the others get no loss and stay at the background value in x_t and
in every sample) and still reconstruct a full 3D surface."""
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import synth_person_shards
from model.config import apply_overrides, load_config, tiny
from model.data import expand_shards, make_loader
from model.diffhuman import DiffHuman
from model.diffusion import Diffusion
from model.losses import training_losses
from model.normalise import ALBEDO, BACKGROUND, DEPTHS, NORMALS
from model.sample import from_shard_example, load_model, sample
from model.train import train

CONFIGS = Path(__file__).resolve().parents[2] / "model" / "configs"
ABLATIONS = {  # file -> channels the model must not diffuse
    "ablation_albedo_normals.toml": np.r_[DEPTHS[0], DEPTHS[1]],
    "ablation_albedo_depth.toml": np.r_[NORMALS[0], NORMALS[1]],
    "ablation_front_only.toml": np.r_[ALBEDO[1], NORMALS[1], DEPTHS[1]],
}
RES = 32
JOB = {"seed": 5, "image": {"resolution": RES}, "camera": {"views_per_scan": 4}, "render": {"spp": 4},
       "points": {"surface": 512, "near_per_sigma": 256, "uniform": 64}, "output": {"examples_per_shard": 4}}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return synth_person_shards(tmp_path_factory.mktemp("ablation_data"), JOB)


def tiny_ablation(name: str):
    """The ablation file's switches on the tiny config at RES px, a few steps."""
    data = tomllib.loads((CONFIGS / name).read_text())
    data.pop("preset")
    data["network"] = {"resolution": RES}
    data["render"] = {"patch": 8}
    data["train"] = {"max_steps": 4, "checkpoint_every": 4, "warmup_steps": 1, "log_every": 1}
    return apply_overrides(tiny(), data, name)


def test_every_ablation_file_is_the_paper_preset_with_one_switch_off():
    assert sorted(p.name for p in CONFIGS.glob("ablation_*.toml")) == sorted(ABLATIONS)
    for name in ABLATIONS:
        cfg = load_config(str(CONFIGS / name))
        assert cfg.preset == "paper" and cfg.network.resolution == 512
        obs = cfg.observations
        assert [obs.albedo, obs.normals, obs.depth, obs.back].count(False) == 1, name


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablation_trains_and_never_diffuses_its_missing_channels(shards, tmp_path, name):
    cfg = tiny_ablation(name)
    missing = ABLATIONS[name]
    model = DiffHuman(cfg)
    assert not model.observed[missing].any() and int(model.observed.sum()) == 14 - len(missing)
    # The x0 losses do not see the missing channels: changing their truth changes nothing, while
    # changing an observed channel does (the control).
    batch = next(iter(make_loader(expand_shards(shards), cfg, resample=True)))
    diffusion = Diffusion(cfg.diffusion)

    def x0_losses(x0):
        torch.manual_seed(0)
        out = training_losses(model, {**batch, "x0": x0}, diffusion, cfg, torch.Generator().manual_seed(7))
        return out["vlb_generate"].item(), out["vlb_render"].item()

    base = x0_losses(batch["x0"])
    changed = batch["x0"].clone()
    changed[:, missing] += 0.5
    assert x0_losses(changed) == base
    observed = int(np.flatnonzero(model.observed.numpy())[0])
    control = batch["x0"].clone()
    control[:, observed] += 0.5
    assert x0_losses(control)[0] != base[0]

    history = []
    result = train(cfg, shards, tmp_path / "run", progress=False, on_step=history.append)
    assert result["step"] == 4 and len(history) == 4
    assert all(np.isfinite(v) for row in history for k, v in row.items() if k != "step")
    model, cfg = load_model(Path(result["checkpoint"]))
    cond = from_shard_example(shards, "synth_person_v000", cfg)
    out = sample(model, cfg, cond, num_samples=2, steps=3, mesh_resolution=32, render_surface=True)
    assert (out["x0"][:, missing] == BACKGROUND).all()                      # never diffused
    assert not (out["x0"][:, np.flatnonzero(model.observed.numpy())] == BACKGROUND).all()
    # The 3D sample has every observation: the surface renders all 14 channels.
    fg = cond.mask[0, 0] > 0
    assert (out["x0_surface"][:, missing][..., fg] != BACKGROUND).any()
