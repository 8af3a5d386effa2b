"""Model and training configuration: dataclasses with one comment per field, two presets
(``paper`` from the DiffHuman paper, ``tiny`` for these 2-core CPUs) and TOML overrides.

    model train --config tiny            # preset
    model train --config my.toml         # preset = "tiny" | "paper" key, then any field overrides
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

from dataprep.format.toml_tables import TableError, fill, read_toml


# Marching-cubes grid of the final mesh of `model sample` / `model eval` (coarse-to-fine from 32^3,
# model.meshing); the paper extracts at 512^3 (--mesh-resolution 512).
DEFAULT_MESH_RESOLUTION = 256


@dataclass(frozen=True)
class NetworkConfig:
    resolution: int = 64                 # training image size (pixels, square); must equal the shards' resolution
    g_channels: tuple[int, ...] = (16, 32, 64)   # g's encoder widths per level (the paper: 64 doubling to 512)
    h_channels: tuple[int, ...] = (16, 32)       # h's encoder widths per level (the paper: 64 doubling to 128)
    feature_dim: int = 32                # g's pixel-aligned feature size (the paper: 256)
    time_dim: int = 64                   # timestep embedding size shared by g, h and s
    light_dim: int = 16                  # illumination code l(I) from g's bottleneck
    f_hidden: int = 64                   # width of the SDF/albedo MLP f
    f_layers: int = 4                    # hidden layers of f
    pe_frequencies: int = 6              # positional encoding octaves of the 3D point in f
    s_hidden: int = 32                   # width of the shading MLP s
    init_radius: float = 0.3             # geometric init: f starts as a sphere of this radius (normalised units)


@dataclass(frozen=True)
class ObservationConfig:
    # How the observation set x0 is represented (model.normalise) and which parts of it are diffused.
    depth_scale_m: float = 0.25          # metres of depth per normalised unit around z_ref (first wave: 1.0)
    albedo: bool = True                  # diffuse A^F (and A^B): the paper's observation-set ablation switches
    normals: bool = True                 # diffuse N^F (and N^B)
    depth: bool = True                   # diffuse D^F (and D^B)
    back: bool = True                    # the back maps too (False: front only)
    loss_average: str = "type"           # "type": albedo, normals, depth weigh equally in x0 losses; "channel": per channel
    depth_loss_weight: float = 1.0       # multiplies the depth channels' weights in the x0 losses (after loss_average)


@dataclass(frozen=True)
class DiffusionConfig:
    timesteps: int = 1000                # T
    schedule: str = "linear"             # "linear" (DDPM betas 1e-4 .. 2e-2) or "cosine" (Nichol & Dhariwal)
    beta_start: float = 1e-4             # linear schedule
    beta_end: float = 2e-2               # linear schedule
    cond_dropout: float = 0.0            # probability of dropping I (classifier-free guidance; paper_cfg: 0.2)
    deterministic: bool = False          # ablation (PHORHUM-like): no diffusion input, x_t = 0 and t = T always
    loss_weighting: str = "none"         # x0 losses over t: "none" (the paper) or "min_snr" (Hang et al. 2023: min(SNR_t, gamma) / gamma)
    min_snr_gamma: float = 5.0           # gamma of "min_snr"
    low_t_fraction: float = 0.0          # share of training draws of t from U{1..low_t_max} instead of U{1..T} (the paper: 0)
    low_t_max: int = 300                 # the low range's end


@dataclass(frozen=True)
class RenderConfig:
    patch: int = 16                      # side of the random patch rendered by sphere tracing (paper: 32)
    patches_per_example: int = 1         # patches per training example and step
    trace_steps: int = 32                # sphere-tracing iterations (paper: ~30 to converge)
    trace_epsilon: float = 1e-3          # |SDF| below which a ray has converged (normalised units)
    grad_clamp: float = 0.1              # |grad f . v| is clamped to at least this in the implicit hit gradient


@dataclass(frozen=True)
class LossConfig:
    # Weights: the paper's supplementary Table (loss summary).
    vlb_render: float = 1.0
    vlb_generate: float = 1.0
    shaded_render: float = 1.0
    shaded_generate: float = 1.0
    surface_sdf: float = 1.0
    surface_albedo: float = 0.2
    surface_normal: float = 0.2
    near_inout: float = 0.2
    near_albedo: float = 0.2
    eikonal: float = 0.05
    mask: float = 0.2                    # not in the paper's table: IDR's mask term on the patch's rays that miss or lie outside the mask (0: off)
    inout_sharpness: float = 50.0        # BCE logit = -sharpness * d (d in normalised units; inside d < 0)
    surface_points: int = 512            # on-surface points drawn per example and step
    near_points: int = 512               # near-surface points drawn per example and step


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 2                  # examples per step per process
    lr: float = 3e-4                     # AdamW peak learning rate
    weight_decay: float = 0.0            # AdamW
    warmup_steps: int = 50               # linear warm-up to lr
    max_steps: int = 300                 # total optimiser steps
    grad_clip: float = 1.0               # global gradient-norm clip; 0: none (the paper mentions none)
    ema_decay: float = 0.999             # EMA of the weights (used for sampling)
    checkpoint_every: int = 100          # steps between atomic checkpoints
    log_every: int = 10                  # steps between JSONL log lines
    seed: int = 0                        # torch/numpy seed (per rank: seed + rank)
    num_workers: int = 0                 # DataLoader worker processes
    shuffle_buffer: int = 64             # examples in the streaming shuffle buffer
    bf16: bool = True                    # bf16 autocast for the U-Nets on CUDA (never on CPU)


@dataclass(frozen=True)
class Config:
    preset: str = "tiny"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    observations: ObservationConfig = field(default_factory=ObservationConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def tiny() -> Config:
    """Trains on these 2-core CPUs in minutes at 32x32 or 64x64."""
    return Config()


def paper() -> Config:
    """The paper's sizes (Sec. Implementation Details): g and h are U-Nets with 13 encoder-decoder
    layers (6 down, bottleneck, 6 up), filters doubling from 64 to 512 (g) and to 128 (h); g
    outputs 256-d pixel-aligned features at 512x512; 32x32 render patches. No condition dropout:
    the paper's main model always sees I (supp., "Classifier-free guidance" and its table: the model
    trained without dropping, row 3, beats the one trained with it on every metric)."""
    return Config(
        preset="paper",
        network=NetworkConfig(resolution=512, g_channels=(64, 128, 256, 512, 512, 512),
                              h_channels=(64, 128, 128, 128, 128, 128), feature_dim=256, time_dim=256,
                              light_dim=64, f_hidden=512, f_layers=8, s_hidden=256),
        render=RenderConfig(patch=32, patches_per_example=1, trace_steps=32),
        loss=LossConfig(surface_points=8192, near_points=8192),
        train=TrainConfig(batch_size=4, lr=1e-4, warmup_steps=2000, max_steps=500_000, checkpoint_every=5000,
                          log_every=100, num_workers=8, shuffle_buffer=2000),
    )


def paper_cfg() -> Config:
    """`paper` trained for classifier-free guidance, as the paper's guidance ablation (supp. table of
    classifier-free guidance, rows 1-2): I dropped with probability 0.2; sample with --guidance."""
    base = paper()
    return dataclasses.replace(base, preset="paper_cfg",
                               diffusion=dataclasses.replace(base.diffusion, cond_dropout=0.2))


PRESETS = {"tiny": tiny, "paper": paper, "paper_cfg": paper_cfg}


class ConfigError(ValueError):
    pass


def _override(base: Config, data: dict, where: str) -> Config:
    """``base`` with the tables of ``data`` replaced, by the loader render jobs use
    (dataprep.format.toml_tables: the same types and refusals); keys are written ``where.section.key``."""
    try:
        return fill(Config, data, base)
    except TableError as error:
        raise ConfigError(f"{'.'.join((where, *error.key))}: {error.reason}") from error


def _check(cfg: Config, where: str) -> Config:
    if cfg.diffusion.loss_weighting not in ("none", "min_snr"):
        raise ConfigError(f"{where}.diffusion.loss_weighting: {cfg.diffusion.loss_weighting!r} is not 'none' or 'min_snr'")
    dc = cfg.diffusion
    if not 0.0 <= dc.low_t_fraction <= 1.0:
        raise ConfigError(f"{where}.diffusion.low_t_fraction: must be in [0, 1], got {dc.low_t_fraction}")
    if not 1 <= dc.low_t_max <= dc.timesteps:
        raise ConfigError(f"{where}.diffusion.low_t_max: must be in 1..timesteps ({dc.timesteps}), got {dc.low_t_max}")
    if not cfg.train.grad_clip >= 0:
        raise ConfigError(f"{where}.train.grad_clip: must be >= 0 (0: no clipping), got {cfg.train.grad_clip}")
    obs = cfg.observations
    if obs.loss_average not in ("type", "channel"):
        raise ConfigError(f"{where}.observations.loss_average: {obs.loss_average!r} is not 'type' or 'channel'")
    if not obs.depth_loss_weight >= 0:
        raise ConfigError(f"{where}.observations.depth_loss_weight: must be >= 0, got {obs.depth_loss_weight}")
    if not obs.depth_scale_m > 0:
        raise ConfigError(f"{where}.observations.depth_scale_m: must be > 0, got {obs.depth_scale_m}")
    if not (obs.albedo or obs.normals or obs.depth):
        raise ConfigError(f"{where}.observations: albedo, normals and depth are all off: nothing to diffuse")
    return cfg


def _missing(cls, data: dict, where: str) -> list[str]:
    """Keys of ``cls`` (recursively) that ``data`` lacks."""
    out = []
    for key, kind in typing.get_type_hints(cls).items():
        if key not in data:
            out.append(f"{where}.{key}")
        elif dataclasses.is_dataclass(kind) and isinstance(data[key], dict):
            out += _missing(kind, data[key], f"{where}.{key}")
    return out


def config_from_dict(data: dict, where: str = "<config>") -> Config:
    """The full Config a checkpoint stores, checked like a TOML file. Every field must be there:
    a missing one means the checkpoint was written by an older version whose defaults may differ
    (a default filled in silently would, e.g., read depth at 0.25 m per unit that was trained at 1 m)."""
    missing = _missing(Config, data, "config")
    if missing:
        hint = (" (trained before the observation representation was part of the config: depth was "
                "normalised over +-1 m and x0 losses averaged per channel; retrain with this version)"
                if "config.observations" in missing else "")
        raise ConfigError(f"{where}: the stored config lacks {', '.join(missing[:6])}"
                          f"{' and more' if len(missing) > 6 else ''}{hint}")
    return _check(_override(Config(), data, where), where)


def apply_overrides(base: Config, data: dict, where: str = "<config>") -> Config:
    """``base`` with the fields of a nested dict (a TOML file's tables) replaced, checked."""
    return _check(_override(base, data, where), where)


def load_config(name_or_path: str) -> Config:
    """A preset name, or a TOML file with an optional ``preset`` key plus overrides."""
    if name_or_path in PRESETS:
        return PRESETS[name_or_path]()
    path = Path(name_or_path)
    try:
        data = read_toml(path)
    except TableError as error:
        hint = f"; presets are {', '.join(PRESETS)}" if error.reason.startswith("cannot read") else ""
        raise ConfigError(f"{path}: {error.reason}{hint}") from error
    preset = data.pop("preset", "tiny")
    if preset not in PRESETS:
        raise ConfigError(f"{path}: preset {preset!r} is not one of {', '.join(PRESETS)}")
    return apply_overrides(PRESETS[preset](), data, str(path))
