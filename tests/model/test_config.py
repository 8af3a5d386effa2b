"""Model configs: presets, TOML overrides of any field, and errors that name the key."""
import pytest

from model.config import ConfigError, load_config, paper, tiny


def test_paper_preset_has_the_papers_sizes():
    cfg = paper()
    assert cfg.network.resolution == 512 and cfg.network.feature_dim == 256
    assert cfg.network.g_channels[0] == 64 and max(cfg.network.g_channels) == 512
    assert max(cfg.network.h_channels) == 128 and len(cfg.network.g_channels) * 2 + 1 == 13
    assert cfg.render.patch == 32 and cfg.diffusion.cond_dropout == 0.0   # paper_cfg: 0.2 (below)
    weights = cfg.loss
    assert (weights.vlb_render, weights.vlb_generate, weights.shaded_render, weights.shaded_generate,
            weights.surface_sdf, weights.surface_albedo, weights.surface_normal, weights.near_inout,
            weights.near_albedo, weights.eikonal) == (1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2, 0.2, 0.2, 0.05)


def test_toml_overrides_any_field_on_a_preset(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('preset = "paper"\n[train]\nlr = 2e-4\nmax_steps = 10\n[network]\ng_channels = [8, 16]\n')
    cfg = load_config(str(path))
    assert cfg.preset == "paper" and cfg.train.lr == 2e-4 and cfg.train.max_steps == 10
    assert cfg.network.g_channels == (8, 16) and cfg.network.feature_dim == 256  # the rest stays paper
    assert load_config("tiny") == tiny()


@pytest.mark.parametrize("text, match", [
    ("[train]\nlrr = 1\n", r"bad.toml.train.lrr: unknown key \(known: .*batch_size"),
    ("[train]\nmax_steps = \"ten\"\n", r"bad.toml.train.max_steps: expected an integer, got 'ten'"),
    ("[train]\nlr = nan\n", r"bad.toml.train.lr: must be a finite number, got nan"),
    ("preset = \"huge\"\n", r"preset 'huge'"),
    ("[network]\ng_channels = [8, \"wide\"]\n", r"bad.toml.network.g_channels: expected an integer, got 'wide'"),
    ("network = 3\n", r"bad.toml.network: expected a table"),
    ("[train\n", r"not valid TOML"),
])
def test_bad_configs_name_the_key(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(str(path))


def test_missing_config_file_mentions_the_presets(tmp_path):
    with pytest.raises(ConfigError, match="presets are tiny, paper"):
        load_config(str(tmp_path / "nope.toml"))


def test_observation_keys_are_checked(tmp_path):
    path = tmp_path / "obs.toml"
    for text, match in (("[observations]\nloss_average = \"pixel\"\n", "loss_average: 'pixel'"),
                        ("[observations]\ndepth_scale_m = 0\n", "depth_scale_m: must be > 0"),
                        ("[observations]\nalbedo = false\nnormals = false\ndepth = false\n", "nothing to diffuse")):
        path.write_text(text)
        with pytest.raises(ConfigError, match=match):
            load_config(str(path))


def test_a_first_wave_checkpoint_config_is_refused_with_the_reason(tmp_path):
    """A checkpoint stores its whole config; one written before `observations` existed was trained
    with depth over +-1 m, and filling in today's default (0.25 m) would misread every depth."""
    import dataclasses
    import json

    import torch

    from model.config import config_from_dict
    from model.diffhuman import DiffHuman
    from model.sample import load_model

    stored = tiny().to_dict()
    assert config_from_dict(json.loads(json.dumps(stored))) == tiny()          # today's round-trips
    old = {k: v for k, v in stored.items() if k != "observations"}
    with pytest.raises(ConfigError, match=r"lacks config.observations.*depth was normalised over \+-1 m"):
        config_from_dict(old, "old.pt")
    old_loss = json.loads(json.dumps(stored))
    del old_loss["loss"]["mask"]
    with pytest.raises(ConfigError, match=r"lacks config.loss.mask"):
        config_from_dict(old_loss, "old.pt")
    # Through model sample / eval's loader, with a real checkpoint file.
    model = DiffHuman(dataclasses.replace(tiny()))
    path = tmp_path / "checkpoint.pt"
    torch.save({"model": model.state_dict(), "ema": model.state_dict(), "config": json.dumps(old)}, path)
    with pytest.raises(ConfigError, match=rf"{path}: the stored config lacks config.observations"):
        load_model(path)
    # And `model train --resume` on that run folder (before any data is read).
    from model.checkpoint import CHECKPOINT
    from model.train import train
    state = {"model": model.state_dict(), "ema": {}, "optimizer": {}, "step": torch.tensor(5),
             "config": json.dumps(old), "rng_torch": torch.get_rng_state(),
             "rng_numpy_keys": torch.zeros(624, dtype=torch.int64), "rng_numpy_pos": torch.tensor(0)}
    torch.save(state, tmp_path / CHECKPOINT)
    with pytest.raises(ConfigError, match="lacks config.observations"):
        train(tiny(), tmp_path / "no_shards_needed", tmp_path, resume=True, progress=False)


@pytest.mark.parametrize("key, value, message", [
    ("low_t_fraction", 1.5, "low_t_fraction: must be in \\[0, 1\\]"),
    ("low_t_max", 0, "low_t_max: must be in 1..timesteps"),
    ("low_t_max", 1001, "low_t_max: must be in 1..timesteps"),
])
def test_low_t_settings_out_of_range_are_refused_with_the_key(key, value, message):
    from model.config import ConfigError, apply_overrides, tiny
    with pytest.raises(ConfigError, match=message):
        apply_overrides(tiny(), {"diffusion": {key: value}}, "run.toml")


def test_configs_and_jobs_are_read_by_one_loader_with_the_same_refusals(tmp_path):
    """model configs and render jobs both go through dataprep.format.toml_tables: a value of the
    wrong type gets the same reason, only the key is written each file's way."""
    from dataprep.jobs.spec import JobError, load_job
    (tmp_path / "job.toml").write_text('[image]\nresolution = "256"\n')
    (tmp_path / "cfg.toml").write_text('[network]\nresolution = "256"\n')
    with pytest.raises(JobError) as job_error:
        load_job(tmp_path / "job.toml")
    with pytest.raises(ConfigError) as config_error:
        load_config(str(tmp_path / "cfg.toml"))
    assert str(job_error.value).endswith("[image] resolution: expected an integer, got '256'")
    assert str(config_error.value).endswith("cfg.toml.network.resolution: expected an integer, got '256'")
    # One value for a list of any length means [x], as the job's sigmas_m
    (tmp_path / "one.toml").write_text("[network]\ng_channels = 8\n")
    assert load_config(str(tmp_path / "one.toml")).network.g_channels == (8,)
