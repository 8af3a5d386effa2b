"""How much a denoiser follows what x_t carries, per observation type (issue 24).

The ambiguity data's people differ in one factor at a time (experiments/modes.py): two people of
a *shape pair* (plain vs backpack, same colour) differ in back depth and back normals, two of a
*colour pair* (blue vs red, same shape) in back albedo. For a pair (A, B), a timestep t and one
noise draw eps shared by both,

    gain_type = <D(x_t^B) - D(x_t^A), x0^B - x0^A>_type / |x0^B - x0^A|^2_type
    x_t^P     = sqrt(abar_t) x0^P + sqrt(1 - abar_t) eps        (inside the mask)

where D(x_t, I, t) is a denoiser's x0 estimate (h's x0_bar, or the observation set rendered from
the implicit surface), both given the same image I (A's), and <.,.>_type sums over the mask's
pixels and the type's back channels in the model's own units (a gain is unit-free: rescaling a
type rescales both sides). 0: D ignores x_t; 1: D moves exactly as x0 does; it is averaged over
DRAWS noise draws and both pairs of the factor. Back depth and back normals are measured on the
shape pairs, back colour on the colour pairs.

``swap="type"`` is the channel-swap variant: x0^B is A's observation set with only the measured
type's back channels taken from B, so D is given a change in that type alone (a denoiser that
reads normals only through depth has a normals gain under the person swap, none under this one).

``controls`` are denoisers whose gains are known without measuring: ``copy`` (x_t / sqrt(abar_t),
exactly 1 for every type), ``ignore`` (a constant, exactly 0) and ``copy_depth`` (x_t's depth
rescaled, everything else constant: depth 1, normals 0, colour 0). Every run reports them beside
the model so that the instrument is checked on the same data and pairs it measures.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from model.diffusion import Diffusion
from model.normalise import ALBEDO, DEPTHS, NORMALS

from .people import load_test_inputs

# Observation type -> (its back channels, the factor whose pairs differ in it).
TYPES = {"depth": (DEPTHS[1], "shape"), "normals": (NORMALS[1], "shape"), "colour": (ALBEDO[1], "colour")}
PAIRS = {"shape": (("plain_blue", "pack_blue"), ("plain_red", "pack_red")),
         "colour": (("plain_blue", "plain_red"), ("pack_blue", "pack_red"))}
STEPS = (50, 100, 300, 500)      # t of the probe (cosine schedule: abar_t 0.99, 0.97, 0.79, 0.49)
DRAWS = 8                        # noise draws per pair and t

# D(x_t (B, 14, H, W), image (B, 3, H, W), t (B,)) -> x0 estimate (B, 14, H, W), model units.
Denoiser = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def generated(model) -> Denoiser:
    """h's x0_bar = h(g(x_t, I, t)): what the sampler steps with."""
    return lambda x_t, image, t: model.generate(model.features(x_t, image, t)[0], t)


def rendered(model, cond) -> Denoiser:
    """The observation set sphere-traced from the implicit surface S(x_t, I): the 3D sample's. Only
    the mask's pixels are traced (the gains read nothing else; background stays 0), as
    model.sample.render_image traces them, with its clip to the data's range."""
    from model.normalise import x0_half_range
    rows, cols = torch.nonzero(cond.mask[0, 0] > 0, as_tuple=True)
    uv = torch.stack([cols, rows], dim=-1).float()
    bound = torch.from_numpy(x0_half_range(model.cfg.observations.depth_scale_m)).view(1, 1, -1)

    def denoise(x_t, image, t):
        n = x_t.shape[0]
        features = model.features(x_t, image, t)[0]
        K, z_ref = cond.K.expand(n, -1, -1), cond.z_ref.expand(n)
        with torch.enable_grad():   # implicit hit points and normals need autograd on the points
            values, hit_front, _, _, _ = model.render_pixels(model.field(features, K, z_ref), K, z_ref,
                                                             uv[None].expand(n, -1, -1))
        values = torch.minimum(torch.maximum(values.detach() * hit_front[..., None], -bound), bound)
        out = torch.zeros_like(x_t)
        out[:, :, rows, cols] = values.permute(0, 2, 1)
        return out
    return denoise


def controls(diffusion: Diffusion) -> dict[str, Denoiser]:
    """Denoisers of known gains (module docstring)."""
    def copy(x_t, image, t):
        return x_t / diffusion.abar(t).sqrt().view(-1, 1, 1, 1)

    def ignore(x_t, image, t):
        return torch.zeros_like(x_t)

    def copy_depth(x_t, image, t):
        copied, out = copy(x_t, image, t), torch.zeros_like(x_t)
        for s in DEPTHS:
            out[:, s] = copied[:, s]
        return out
    return {"copy": copy, "ignore": ignore, "copy_depth": copy_depth}


def _projection(delta_out: torch.Tensor, delta_x0: torch.Tensor, channels: slice, mask: torch.Tensor) -> torch.Tensor:
    """Per draw: <delta_out, delta_x0> / |delta_x0|^2 over the mask and the channels. (B,)"""
    m = mask[:, :1] > 0
    d_out, d_x0 = delta_out[:, channels] * m, delta_x0[:, channels] * m
    return (d_out * d_x0).sum(dim=(1, 2, 3)) / (d_x0 ** 2).sum(dim=(1, 2, 3))


@torch.no_grad()
def gains(denoise: Denoiser, diffusion: Diffusion, x0: dict[str, torch.Tensor], image: dict[str, torch.Tensor],
          mask: torch.Tensor, *, steps=STEPS, draws: int = DRAWS, swap: str = "person", seed: int = 0) -> dict:
    """{type: {str(t): gain}} averaged over draws and the factor's two pairs, plus "pairs": each
    pair's value. x0/image: person -> (1, 14, H, W) / (1, 3, H, W) in model units; mask (1, 1, H, W),
    the same for every person (the ambiguity data: checked by experiments.ambiguity)."""
    if swap not in ("person", "type"):
        raise ValueError(f"swap must be 'person' or 'type', got {swap!r}")
    out = {name: {} for name in TYPES}
    per_pair = {}
    m = mask.expand(draws, -1, -1, -1)
    for name, (channels, factor) in TYPES.items():
        for t_value in steps:
            generator = torch.Generator().manual_seed(seed * 1_000_003 + t_value)   # the same draws for every type
            t = torch.full((draws,), t_value, dtype=torch.long)
            values = []
            for a, b in PAIRS[factor]:
                x0_a = x0[a]
                x0_b = x0[b] if swap == "person" else _with_channels(x0[a], x0[b], channels)
                delta = (x0_b - x0_a).expand(draws, -1, -1, -1)
                if not bool(((delta[:1, channels] * (m[:1, :1] > 0)) ** 2).sum() > 0):
                    raise ValueError(f"{a} and {b} do not differ in back {name} on the mask")
                noise = torch.randn((draws, *x0_a.shape[1:]), generator=generator)
                cond = image[a].expand(draws, -1, -1, -1)
                x_t_a = diffusion.q_sample(x0_a.expand(draws, -1, -1, -1), t, m, noise)
                x_t_b = diffusion.q_sample(x0_b.expand(draws, -1, -1, -1), t, m, noise)
                value = float(_projection(denoise(x_t_b, cond, t) - denoise(x_t_a, cond, t), delta, channels, m).mean())
                per_pair[f"{name} {a}->{b} t={t_value}"] = value
                values.append(value)
            out[name][str(t_value)] = float(np.mean(values))
    out["pairs"] = per_pair
    return out


def _with_channels(base: torch.Tensor, source: torch.Tensor, channels: slice) -> torch.Tensor:
    out = base.clone()
    out[:, channels] = source[:, channels]
    return out


def instrument(denoisers: dict[str, Denoiser], diffusion: Diffusion, x0: dict, image: dict, mask: torch.Tensor,
               *, steps=STEPS, draws: int = DRAWS, seed: int = 0, with_controls: bool = True) -> dict:
    """Gains of each named denoiser (and of the controls) under both swaps:
    {denoiser: {"person": gains(...), "type": gains(...)}}."""
    every = {**(controls(diffusion) if with_controls else {}), **denoisers}
    return {name: {swap: gains(d, diffusion, x0, image, mask, steps=steps, draws=draws, swap=swap, seed=seed)
                   for swap in ("person", "type")}
            for name, d in every.items()}


def controls_hold(result: dict, tolerance: float = 1e-3) -> list[str]:
    """What is wrong with the controls' gains in an ``instrument`` result (empty: all as expected)."""
    expected = {"copy": {"depth": 1.0, "normals": 1.0, "colour": 1.0},
                "ignore": {"depth": 0.0, "normals": 0.0, "colour": 0.0},
                "copy_depth": {"depth": 1.0, "normals": 0.0, "colour": 0.0}}
    problems = []
    for name, want in expected.items():
        for swap, measured in result[name].items():
            for kind, value in want.items():
                for t, got in measured[kind].items():
                    if abs(got - value) > tolerance:
                        problems.append(f"control {name} ({swap} swap): {kind} gain at t = {t} is {got:.4f}, "
                                        f"expected {value}")
    return problems


def measure_checkpoint(checkpoint, data_run, *, surface: bool = False, use_ema: bool = True, **kwargs) -> dict:
    """The instrument on one checkpoint, with the test views of an ambiguity run's data
    (``data_run``/data/test) as the four people."""
    from model.sample import load_model

    model, cfg = load_model(checkpoint, use_ema=use_ema)
    conds = load_test_inputs(data_run, cfg)
    first = next(iter(conds.values()))
    denoisers = {"generated": generated(model)}
    if surface:
        denoisers["surface"] = rendered(model, first)
    return instrument(denoisers, Diffusion(cfg.diffusion), {k: c.x0 for k, c in conds.items()},
                      {k: c.image for k, c in conds.items()}, first.mask, **kwargs)


def table(result: dict) -> str:
    """Markdown: one row per denoiser and swap, one column per type and t ("-" where a denoiser
    was not measured at that t)."""
    entries = {name: by_swap for name, by_swap in result.items() if isinstance(by_swap, dict) and "person" in by_swap}
    steps = sorted({t for by_swap in entries.values() for t in by_swap["person"]["depth"]}, key=int)
    header = ["denoiser", "swap"] + [f"{kind} t={t}" for kind in TYPES for t in steps]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, by_swap in entries.items():
        for swap, measured in by_swap.items():
            cells = [f"{measured[kind][t]:.3f}" if t in measured[kind] else "-" for kind in TYPES for t in steps]
            lines.append("| " + " | ".join([name, swap] + cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    import argparse
    import json
    from pathlib import Path
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="an ambiguity run's folder (its data/test)")
    parser.add_argument("--surface", action="store_true", help="also the rendered surface (slower)")
    parser.add_argument("--raw", action="store_true", help="the raw weights, not the EMA")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    result = measure_checkpoint(args.checkpoint, args.data, surface=args.surface, use_ema=not args.raw)
    problems = controls_hold(result)
    print(table(result))
    print("controls: " + ("as expected" if not problems else "; ".join(problems)))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
