"""experiments/gradients.py: each loss term's gradient reaches exactly the networks its graph runs
through (known from the model's structure: vlb_generate through h and g, never f; vlb_render
and the 3D terms through f (and g), never h or s; shaded_generate through s and h, never f), and
the total obeys the triangle inequality over the parts."""
import dataclasses

import pytest
import torch

from conftest import synth_person_shards
from experiments import gradients
from model.config import tiny
from model.diffhuman import DiffHuman

RES = 32
JOB = {"seed": 7, "image": {"resolution": RES}, "camera": {"views_per_scan": 2}, "render": {"spp": 4},
       "points": {"surface": 256, "near_per_sigma": 128, "uniform": 64}, "output": {"examples_per_shard": 2}}


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    shards = synth_person_shards(tmp_path_factory.mktemp("gradient_data"), JOB)
    cfg = tiny()
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, resolution=RES),
                              render=dataclasses.replace(cfg.render, patch=8))
    torch.manual_seed(0)
    return gradients.term_gradients(DiffHuman(cfg), cfg, shards, batches=1)


def test_each_term_reaches_only_the_networks_it_runs_through(result):
    assert result["vlb_generate"]["h"] > 0 and result["vlb_generate"]["g"] > 0
    assert result["vlb_generate"]["f"] == 0 and result["vlb_generate"]["s"] == 0
    # (at initialisation f's feature input is zero, so nothing of f's terms reaches g yet)
    assert result["vlb_render"]["f"] > 0 and result["vlb_render"]["h"] == 0
    for name in ("surface_sdf", "near_inout", "eikonal"):
        assert result[name]["f"] > 0 and result[name]["h"] == 0 and result[name]["s"] == 0
    assert result["shaded_generate"]["s"] > 0 and result["shaded_generate"]["h"] > 0
    assert result["shaded_generate"]["f"] == 0


def test_the_total_is_the_norm_of_the_summed_gradient(result):
    for network in gradients.NETWORKS:
        parts = [by_net[network] for name, by_net in result.items() if name != "total"]
        assert result["total"][network] <= sum(parts) + 1e-6          # triangle inequality
    assert set(result["total"]) == set(gradients.NETWORKS)
