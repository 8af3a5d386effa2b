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
    ("[train]\nlrr = 1\n", r"bad.toml.train: unknown key 'lrr'"),
    ("[train]\nmax_steps = \"ten\"\n", r"bad.toml.train.max_steps: expected int"),
    ("preset = \"huge\"\n", r"preset 'huge'"),
    ("[network]\ng_channels = 3\n", r"g_channels: expected a list"),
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
