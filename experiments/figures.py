"""Figures and the markdown report of the ambiguity experiment (experiments/ambiguity.py).

- samples_back.png: the input, the four modes' backs, the deterministic back and diffusion
  samples' backs (back albedo above, back normals below) for the first test input;
- variance.png: per-pixel variance over the samples, front | back, albedo and normals, each
  pair on one colour scale (white = the back's 99th percentile) so front and back compare;
- mode_scatter.png: every sample's (colour, shape) coordinates (experiments/modes.py) with the
  modes at the corners, the tolerance squares around them, and the deterministic answers.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from model.normalise import ALBEDO, NORMALS
from model.sample import heatmap

from . import gains, modes

SCALE = 4                    # nearest-neighbour upscaling of 32 px maps for the page
GREY = np.array([0.25, 0.25, 0.25])
CASE_COLOURS = {"plain_blue": (40, 90, 230), "plain_red": (220, 50, 40), "pack_blue": (20, 160, 200),
                "pack_red": (230, 140, 20)}


def _tile(rgb01: np.ndarray, mask: np.ndarray) -> Image.Image:
    rgb = np.where(mask[..., None], np.clip(rgb01, 0, 1), GREY)
    image = Image.fromarray((rgb * 255).astype(np.uint8))
    return image.resize((image.width * SCALE, image.height * SCALE), Image.Resampling.NEAREST)


def albedo_tile(x: np.ndarray, mask: np.ndarray, side: int = 1) -> Image.Image:
    return _tile(((x[..., ALBEDO[side]] + 1) / 2) ** (1 / 2.2), mask)   # linear albedo, shown in sRGB


def normal_tile(x: np.ndarray, mask: np.ndarray, side: int = 1) -> Image.Image:
    return _tile((x[..., NORMALS[side]] + 1) / 2, mask)


def samples_grid(path: Path, image: np.ndarray, truth: dict, deterministic: dict, samples: dict,
                 mask: np.ndarray, columns: int = 12) -> None:
    """Rows: back albedo and back normals of the surface renders, then of the generated x0_bar;
    the modes (ground truth) repeat on every row pair."""
    size, gap, top = mask.shape[0] * SCALE, 6, 14
    groups = [("modes", len(modes.MODES)), ("deterministic", 1), ("diffusion samples", columns)]
    width = size + gap + sum(n * size + gap for _, n in groups)
    canvas = Image.new("RGB", (width, top + 4 * size + 3 * gap), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    draw.text((0, 0), "input", fill=(0, 0, 0))
    canvas.paste(_tile(((image + 1) / 2), mask), (0, top))
    for row, kind in enumerate(("surface", "generated")):
        y = top + row * 2 * (size + gap)
        draw.text((2, y + 2 * size + gap - 12), kind, fill=(0, 0, 0))
        x = size + gap
        for label, group in (("modes", [truth[name] for name in modes.MODES]), ("deterministic", [deterministic[kind]]),
                             ("diffusion samples", list(samples[kind][:columns]))):
            if row == 0:
                draw.text((x, 0), label, fill=(0, 0, 0))
            for obs in group:
                canvas.paste(albedo_tile(obs, mask), (x, y))
                canvas.paste(normal_tile(obs, mask), (x, y + size))
                x += size
            x += gap
    canvas.save(path)


def variance_figure(path: Path, samples: np.ndarray, mask: np.ndarray) -> None:
    variance = samples.var(axis=0)
    size, gap, top = mask.shape[0] * SCALE, 6, 14
    canvas = Image.new("RGB", (4 * size + 3 * gap, top + size), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    x = 0
    for kind, slices in (("albedo", ALBEDO), ("normals", NORMALS)):
        front, back = (variance[..., s].mean(-1) for s in slices)
        scale = float(np.percentile(back[mask], 99)) if mask.any() else 1.0
        for side, values in (("front", front), ("back", back)):
            tile = heatmap(values, mask, scale=scale)
            canvas.paste(tile.resize((size, size), Image.Resampling.NEAREST), (x, top))
            draw.text((x, 0), f"{kind} {side}", fill=(0, 0, 0))
            x += size + gap
    canvas.save(path)


def mode_scatter(path: Path, report: dict, kind: str, size: int = 320) -> None:
    lo, hi = -0.5, 1.5
    to_px = lambda value: int(round((value - lo) / (hi - lo) * (size - 1)))  # noqa: E731
    canvas = Image.new("RGB", (size, size), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    t = modes.TOLERANCE
    for colour in (0, 1):
        for shape in (0, 1):
            x0, x1 = to_px(colour - t), to_px(colour + t)
            y0, y1 = size - 1 - to_px(shape + t), size - 1 - to_px(shape - t)
            draw.rectangle((x0, y0, x1, y1), outline=(150, 150, 150))
            name = f"{modes.FACTOR_VALUES['shape'][shape]}_{modes.FACTOR_VALUES['colour'][colour]}"
            draw.text((x0 + 2, y0 + 2), name, fill=(90, 90, 90))
    cx, cy = to_px(0.5), size - 1 - to_px(0.5)
    draw.text((cx - 12, cy + 6), "mean", fill=(90, 90, 90))
    for case, entry in report["diffusion"].items():
        for s in entry["samples"]:
            s = s[kind]
            x, y = to_px(s["lambda"]["colour"]), size - 1 - to_px(s["lambda"]["shape"])
            draw.ellipse((x - 3, y - 3, x + 3, y + 3), fill=CASE_COLOURS[case])
    for entry in report["deterministic"].values():
        entry = entry[kind]
        x, y = to_px(entry["lambda"]["colour"]), size - 1 - to_px(entry["lambda"]["shape"])
        draw.line((x - 5, y - 5, x + 5, y + 5), fill=(0, 0, 0), width=2)
        draw.line((x - 5, y + 5, x + 5, y - 5), fill=(0, 0, 0), width=2)
    draw.text((4, size - 14), "colour: blue -> red", fill=(0, 0, 0))
    draw.text((size - 110, 4), "shape: plain -> pack", fill=(0, 0, 0))
    draw.text((4, 4), kind, fill=(0, 0, 0))
    canvas.save(path)


def write_all(folder: Path, image: np.ndarray, truth: dict, mask: np.ndarray, deterministic: dict, samples: dict,
              report: dict) -> None:
    """``image``: the first test input's conditioning image (H, W, 3) in [-1, 1] (sRGB)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    first = modes.MODES[0]
    samples_grid(folder / "samples_back.png", image, truth, deterministic[first], samples[first], mask)
    for kind in ("surface", "generated"):
        variance_figure(folder / f"variance_{kind}.png", samples[first][kind], mask)
        mode_scatter(folder / f"mode_scatter_{kind}.png", report, kind)


def _f(value, digits=3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


KIND_TITLES = {"surface": "reconstructed surface (rendered)", "generated": "generated x0_bar"}


def markdown_report(report: dict) -> str:
    preset = report["preset"]
    lines = [f"Preset: {', '.join(f'{k} {v}' for k, v in preset.items())}.", ""]
    if "variant" in report:
        lines += [f"Variant: `{report['variant']['name']}` ({report['variant']['what']}).", ""]
    a = report["ambiguity"]
    lines += [f"Inputs: masks identical {a['masks_identical']}, front maps max |difference| "
              f"{a['front_maps_max_abs_difference']:.3g}, conditioning images RMS difference {a['image_rms_difference']:.3f} "
              f"(path-tracing noise); {report['mask_pixels']} foreground pixels, of which the colour modes differ on "
              f"{report['regions']['colour']}, the shape modes' back depth on {report['regions']['shape']} and their back "
              f"normals on {report['regions'].get('normals', 'n/a')}.", ""]
    kinds = list(report["summary"])
    lines += ["**Mode coverage** (diffusion, final only, all test inputs; a sample is valid when both coordinates "
              f"are within {modes.TOLERANCE} of a mode):", "",
              "| observations | " + " | ".join(modes.MODES) + " | none (invalid) | colour valid | shape valid | red | pack |",
              "|" + "---|" * (len(modes.MODES) + 6)]
    for kind in kinds:
        s = report["summary"][kind]
        lines.append(f"| {KIND_TITLES[kind]} | " + " | ".join(_f(s["mode_fraction"][m], 2) for m in modes.MODES) +
                     f" | {_f(s['invalid_fraction'], 2)} | {_f(s['colour_valid_fraction'], 2)} | "
                     f"{_f(s['shape_valid_fraction'], 2)} | {_f(s['colour_fraction_red'], 2)} | {_f(s['shape_fraction_pack'], 2)} |")
    lines += ["", "**Distance of the back to the modes** (RMS over back albedo, normals, depth; normalised units; "
              "lambda: 0 and 1 are the modes, 0.5 their mean):", "",
              "| observations | model | to the nearest mode | to the mean of the modes | mean lambda colour | mean lambda shape |",
              "|---|---|---|---|---|---|"]
    for kind in kinds:
        s = report["summary"][kind]
        if s["deterministic_nearest_rmse"] is not None:
            lines += [f"| {KIND_TITLES[kind]} | deterministic | {_f(s['deterministic_nearest_rmse'])} | "
                  f"{_f(s['deterministic_mean_rmse'])} | {_f(s['deterministic_lambda']['colour'], 2)} | "
                  f"{_f(s['deterministic_lambda']['shape'], 2)} |"]
        lines += [f"| {KIND_TITLES[kind]} | diffusion (per sample) | {_f(s['diffusion_nearest_rmse'])} | "
                  f"{_f(s['diffusion_mean_rmse'])} | | |"]
    lines += ["", "**Variance over samples**, front vs back (mean over the mask and the test inputs):", "",
              "| observations | layers | front | back | back / front |", "|---|---|---|---|---|"]
    for kind in kinds:
        lines += [f"| {KIND_TITLES[kind]} | {name} | {v['front']:.2e} | {v['back']:.2e} | {v['ratio']:.1f} |"
                  for name, v in report["summary"][kind]["variance"].items()]
    if "per_input" in report:
        lines += ["", "**Per test input** (fraction of its samples within the tolerance of each end of each factor; "
                  "the goal: every input has each back shape and each colour in at least 25% of its samples):", "",
                  "| observations | input | plain | pack | blue | red |", "|---|---|---|---|---|---|"]
        for kind, block in report["per_input"].items():
            for case, row in block["inputs"].items():
                lines.append(f"| {KIND_TITLES[kind]} | {case} | {_f(row['shape_plain'], 2)} | {_f(row['shape_pack'], 2)} | "
                             f"{_f(row['colour_blue'], 2)} | {_f(row['colour_red'], 2)} |")
            lines.append(f"| {KIND_TITLES[kind]} | goal met | {block['goal_met']} | | | |")
    if "gains" in report:
        g = {name: v for name, v in report["gains"].items() if name != "control_problems"}
        lines += ["", "**Gains: does the denoiser follow the back in x_t?** (experiments/gains.py; per observation "
                  "type, the change of the estimate when x_t is swapped between two people who differ in that type, "
                  "projected on their true difference: 0 ignores x_t, 1 follows it exactly; person swap: the whole "
                  "person; type swap: that type's back channels only; copy, ignore and copy_depth are the "
                  "instrument's controls):", "", gains.table(g), "",
                  "Controls: " + ("as expected (1, 0, depth only)" if not report["gains"]["control_problems"]
                                  else "; ".join(report["gains"]["control_problems"]))]
    ns = [int(key.removeprefix("best_of_")) for key in next(iter(report["best_of_n"][kinds[0]].values())) if key != "mean"]
    lines += ["", "**Best of N** (each input's own back is the truth; mean over inputs; PSNR in dB, angles in degrees):", "",
              "| observations | metric | " + " | ".join(f"N = {n}" for n in ns) + " | mean over samples |",
              "|---|---|" + "---|" * len(ns) + "---|"]
    for kind in kinds:
        for name, row in report["best_of_n"][kind].items():
            lines.append(f"| {KIND_TITLES[kind]} | {name} | " + " | ".join(_f(row[f"best_of_{n}"], 2) for n in ns) +
                         f" | {_f(row['mean'], 2)} |")
    st = report.get("strategies")
    if st is not None:
        lines += ["", "**Render strategies** (first test input, same seeds; quality of the reconstructed surface):", "",
                  "| strategy | render passes | s / sample | back albedo RMSE to nearest mode | front albedo PSNR | valid |",
                  "|---|---|---|---|---|---|"]
        for label, row in st.items():
            if isinstance(row, dict):
                lines.append(f"| {label} | {row['render_passes']} | {row['seconds_per_sample']:.2f} | "
                             f"{row['back_albedo_rmse_nearest_mode']:.3f} | {row['albedo_front_psnr']:.2f} | "
                             f"{row['valid_fraction']:.2f} |")
        lines += ["", f"every step / final only: {st['speedup_final_only_vs_every_step']:.1f}x", ""]
    if "seconds" in report:
        t = report["seconds"]
        lines += [f"Render seconds: {t['render']}; training: " + ", ".join(
            f"{name} {v['steps']} steps in {v['seconds']:.0f} s ({v['s_per_step']:.3f} s/step)" for name, v in t["training"].items()), ""]
    return "\n".join(lines)
