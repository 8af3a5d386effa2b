"""`model sample`: several plausible 3D humans for one conditioning image.

Per sample: the mesh (PLY, GLB, OBJ with vertex albedo), the observation set (EXR in the
dataset's format + PNG preview) and a shaded re-render; per input: diversity heat-maps
(per-pixel variance over samples, front and back) and a JSON summary with per-step timings.
The denoising strategy is DDIM with generate everywhere and a surface reconstruction at the
end (the paper's default) unless ``render_every`` > 0 asks for render steps.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from dataprep.format.exr import write_example
from dataprep.format.preview import write_contact_sheet
from dataprep.format.shards import read_shard

from .config import DEFAULT_MESH_RESOLUTION, Config
from .data import expand_shards
from .diffhuman import DiffHuman
from .diffusion import Diffusion
from .meshing import export_mesh, extract_mesh, person_bounds
from .normalise import (ALBEDO, DEPTHS, NORMALS, SLICES, X0_CHANNELS, denormalise_x0, normalise_x0, reference_depth, tone_map,
                        srgb_encode, x0_half_range)
from .samplers import ddim_sample, guided, initial_noise
from .checkpoint import load_checkpoint


@dataclass
class Conditioning:
    """One input, in the model's units: image (1, 3, H, W) in [-1, 1], mask (1, 1, H, W), K, z_ref."""

    key: str
    image: torch.Tensor
    mask: torch.Tensor
    K: torch.Tensor
    z_ref: torch.Tensor
    x0: torch.Tensor | None = None   # the true observation set when the input comes from a shard


def load_model(checkpoint: Path, device="cpu", use_ema: bool = True) -> tuple[DiffHuman, Config]:
    from .config import ConfigError, config_from_dict
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        state = load_checkpoint(path)
        cfg = config_from_dict(json.loads(state["config"]), str(path))
    except ConfigError:
        raise                # a checkpoint of an older version: its message says what differs
    except Exception as error:  # noqa: BLE001 - torch.load raises pickle, EOF and runtime errors alike
        reason = str(error).strip().splitlines()[0][:160] if str(error).strip() else type(error).__name__
        raise ValueError(f"{path}: not a model checkpoint of this toolkit ({reason})") from error
    model = DiffHuman(cfg)
    model.load_state_dict(state["ema" if use_ema else "model"])
    return model.to(device).eval(), cfg


def conditioning_from_example(example, cfg: Config, where: str = "") -> Conditioning:
    """A decoded shard example (dataprep.format.shards.Example) with its true camera and x0."""
    from dataprep.format.schema import observation_set
    layers, camera = example.layers, example.meta["camera"]
    resolution = cfg.network.resolution
    if layers["mask"].shape[0] != resolution:
        raise ValueError(f"{where}{example.key}: {layers['mask'].shape[0]}px, the checkpoint's resolution is {resolution}")
    mask = layers["mask"][..., 0] > 0
    z_ref = reference_depth(np.array(camera["cam_to_world"]))
    image = tone_map(layers["rgb"][..., :3])
    image[~mask] = -1.0
    x0 = normalise_x0(observation_set(layers), mask, z_ref, cfg.observations.depth_scale_m)
    return Conditioning(example.key, torch.from_numpy(image).permute(2, 0, 1)[None],
                        torch.from_numpy(mask.astype(np.float32))[None, None],
                        torch.tensor(camera["K"], dtype=torch.float32)[None], torch.tensor([z_ref], dtype=torch.float32),
                        torch.from_numpy(x0).permute(2, 0, 1)[None])


def from_shard_example(shards, key: str, cfg: Config) -> Conditioning:
    """An example of a rendered dataset, with its true camera (and x0 for evaluation)."""
    for path in expand_shards(shards):
        for example in read_shard(path):
            if example.key == key:
                return conditioning_from_example(example, cfg, f"{path}:")
    raise ValueError(f"{shards}: no example with key {key!r}")


def make_denoiser(model: DiffHuman, cond: Conditioning, samples: int, guidance: float, trace: dict):
    """The denoise(x_t, t, render) callable of the samplers for ``samples`` copies of one input."""
    image = cond.image.expand(samples, -1, -1, -1)
    K, z_ref = cond.K.expand(samples, -1, -1), cond.z_ref.expand(samples)
    mask = cond.mask.expand(samples, -1, -1, -1)

    def predict(x_t, t, render, condition):
        features, light, t_emb = model.features(x_t, condition, t)
        if not render:
            return model.generate(features, t)
        return render_image(model, features, K, z_ref, mask)

    @torch.no_grad()
    def denoise(x_t, t, render):
        if model.cfg.diffusion.deterministic:
            from .losses import deterministic_input
            x_t, t = deterministic_input(x_t, Diffusion(model.cfg.diffusion))
        trace["last"] = (x_t, t)
        x0 = predict(x_t, t, render, image)
        if guidance != 1.0:
            x0 = guided(x0, predict(x_t, t, render, torch.zeros_like(image)), guidance)
        return x0

    return denoise


def render_image(model: DiffHuman, features, K, z_ref, mask, chunk: int = 2048) -> torch.Tensor:
    """render: sphere-trace every foreground pixel of every sample -> x0_hat (B, 14, H, W), all 14
    channels (a 3D surface has every observation, whatever the observation set diffused), clipped
    to the data's range."""
    b, _, h, w = mask.shape
    field = model.field(features, K, z_ref)
    out = torch.zeros(b, X0_CHANNELS, h, w)
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    uv = torch.stack([cols.reshape(-1), rows.reshape(-1)], -1).float()
    for start in range(0, h * w, chunk):
        part = uv[start:start + chunk][None].expand(b, -1, -1)
        with torch.enable_grad():  # implicit hit points and normals need autograd on the points
            values, hit_front, hit_back, _, _ = model.render_pixels(field, K, z_ref, part)
        values = values.detach()
        values[~hit_front] = 0.0
        out.view(b, X0_CHANNELS, -1)[:, :, start:start + chunk] = values.permute(0, 2, 1)
    bound = torch.from_numpy(x0_half_range(model.cfg.observations.depth_scale_m)).view(1, -1, 1, 1)
    out = torch.minimum(torch.maximum(out, -bound), bound)
    return torch.where(mask > 0, out, torch.zeros_like(out))


def sample(model: DiffHuman, cfg: Config, cond: Conditioning, *, num_samples: int, steps: int = 100,
           eta: float = 0.0, render_every: int = 0, guidance: float = 1.0, seed: int = 0,
           mesh_resolution: int = DEFAULT_MESH_RESOLUTION, render_surface: bool = False) -> dict:
    """Draw ``num_samples`` observation sets and surfaces; sample i depends only on seed + i.

    ``render_surface``: also return "x0_surface", the observation set of the reconstructed
    surface S^(1) itself (sphere-traced). With render steps the last x0 already is that; with
    final-only sampling "x0" is generate's last prediction and this adds one render.
    """
    diffusion = Diffusion(cfg.diffusion)
    if cfg.diffusion.deterministic:
        steps = 1  # one prediction from (x_t = 0, t = T): every "sample" is the same answer
    seeds = [seed + i for i in range(num_samples)]
    x_T, generators = initial_noise((X0_CHANNELS, *cond.mask.shape[2:]), seeds)
    trace, timings = {}, []
    start = time.perf_counter()
    # Channels outside the observation set (an ablation) are held at BACKGROUND like the background.
    observed = cond.mask.expand(num_samples, -1, -1, -1) * model.observed.view(1, -1, 1, 1)
    x0 = ddim_sample(make_denoiser(model, cond, num_samples, guidance, trace), x_T, observed, diffusion, steps, eta,
                     generators, render_every, half_range=model.x0_half_range,
                     callback=lambda info: timings.append({"t": info["t"], "render": info["render"],
                                                           "seconds": round(info["seconds"], 4)}))
    loop_seconds = time.perf_counter() - start
    # The surface of the last step, S = S^(1)(x_1, I): reconstruct it, no rasterisation.
    x_1, t_1 = trace["last"]
    meshes, reasons = [], []
    start = time.perf_counter()
    with torch.no_grad():
        features, _, _ = model.features(x_1, cond.image.expand(num_samples, -1, -1, -1), t_1)
    x0_surface = None
    if render_surface:
        x0_surface = x0 if any(step["render"] for step in timings[-1:]) else render_image(
            model, features, cond.K.expand(num_samples, -1, -1), cond.z_ref.expand(num_samples),
            cond.mask.expand(num_samples, -1, -1, -1))
    lo, hi = person_bounds(float(cond.z_ref))
    for i in range(num_samples):
        field = model.field(features[i:i + 1], cond.K, cond.z_ref)
        sdf = lambda p, field=field: field(p[None])[0][0]  # noqa: E731
        colour = lambda p, field=field: field(p[None])[1][0]  # noqa: E731
        result = extract_mesh(sdf, lo, hi, mesh_resolution, vertex_colors_fn=colour)
        meshes.append(result.mesh)
        reasons.append(result.reason)
    mesh_seconds = time.perf_counter() - start
    return {"x0": x0, "x0_surface": x0_surface, "meshes": meshes, "mesh_reasons": reasons, "seeds": seeds, "steps": timings,
            "seconds": {"denoising": loop_seconds, "surface": mesh_seconds,
                        "per_sample": (loop_seconds + mesh_seconds) / num_samples}}


def _layers(x0_sample: torch.Tensor, cond: Conditioning, shaded: np.ndarray, depth_scale_m: float) -> dict:
    """One sample's x0 (14, H, W) -> schema layers in stored units (for EXR and previews)."""
    mask = cond.mask[0, 0].numpy() > 0
    values = denormalise_x0(x0_sample.permute(1, 2, 0).numpy(), float(cond.z_ref), depth_scale_m)
    values[~mask] = 0.0
    layers = {name: values[..., s] for name, s in SLICES.items()}
    layers["mask"] = mask[..., None].astype(np.float32)
    layers["rgb"] = np.concatenate([shaded * mask[..., None], mask[..., None]], axis=-1).astype(np.float32)
    return layers


def heatmap(variance: np.ndarray, mask: np.ndarray, scale: float | None = None) -> Image.Image:
    """Per-pixel variance -> a black-red-yellow-white PNG; white = ``scale``, by default the 99th
    percentile in the mask (pass one scale to make several maps comparable)."""
    if scale is None:
        scale = np.percentile(variance[mask], 99) if mask.any() else 1.0
    v = np.clip(variance / max(scale, 1e-12), 0, 1)
    rgb = np.stack([np.clip(3 * v, 0, 1), np.clip(3 * v - 1, 0, 1), np.clip(3 * v - 2, 0, 1)], -1)
    rgb[~mask] = 0.15
    return Image.fromarray((rgb * 255).astype(np.uint8))


def shaded_images(model: DiffHuman, cond: Conditioning, x0: torch.Tensor) -> np.ndarray:
    """C = A^F ⊙ s(N^F, l(I), t = 1) for each sampled x0 (B, 14, H, W) -> (B, H, W, 3) in [0, inf)."""
    from .losses import channels_last, shading_inputs
    with torch.no_grad():
        t1 = torch.ones(x0.shape[0], dtype=torch.long)
        _, light, t_emb = model.features(x0, cond.image.expand(x0.shape[0], -1, -1, -1), t1)
        albedo, normals = shading_inputs(channels_last(x0))
        return model.shade(albedo, normals, light, t_emb).numpy()


def write_outputs(model: DiffHuman, cond: Conditioning, result: dict, out: Path) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    x0 = result["x0"]
    mask = cond.mask[0, 0].numpy() > 0
    files = []
    shaded_all = shaded_images(model, cond, x0)
    for i in range(x0.shape[0]):
        shaded = shaded_all[i]
        layers = _layers(x0[i], cond, shaded, model.cfg.observations.depth_scale_m)
        stem = out / f"sample_{i:02d}"
        write_example(stem.with_suffix(".exr"), layers)
        write_contact_sheet(stem.with_suffix(".png"), layers)
        Image.fromarray((srgb_encode(np.clip(shaded, 0, 1)) * 255 * mask[..., None]).round().astype(np.uint8)).save(
            f"{stem}_shaded.png")
        files += [stem.with_suffix(".exr").name, stem.with_suffix(".png").name, f"{stem.name}_shaded.png"]
        if result["meshes"][i] is not None:
            for ext in (".ply", ".glb", ".obj"):
                export_mesh(result["meshes"][i], stem.with_suffix(ext))
                files.append(stem.with_suffix(ext).name)
    variance = x0.permute(0, 2, 3, 1).numpy().var(axis=0)
    for side, index in (("front", 0), ("back", 1)):
        for name, slices in (("albedo", ALBEDO), ("normal", NORMALS), ("depth", DEPTHS)):
            heatmap(variance[..., slices[index]].mean(-1), mask).save(out / f"variance_{name}_{side}.png")
            files.append(f"variance_{name}_{side}.png")
    summary = {"key": cond.key, "samples": x0.shape[0], "seeds": result["seeds"], "seconds": result["seconds"],
               "steps": result["steps"], "meshes": [r or "ok" for r in result["mesh_reasons"]],
               "variance_front_back": {"albedo": [float(variance[..., s].mean(-1)[mask].mean()) for s in ALBEDO],
                                       "normal": [float(variance[..., s].mean(-1)[mask].mean()) for s in NORMALS],
                                       "depth": [float(variance[..., s].mean(-1)[mask].mean()) for s in DEPTHS]},
               "files": files}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


PERSON_HEIGHT_M = 1.75        # assumed height of a person in a real photo (sets z_ref)
PHOTO_FOV_DEG = 30.0          # assumed horizontal field of view of the crop (the training default's centre)
FRAMING_MARGIN = 1.05         # dataprep's default margin: the bounding sphere x 1.05 fills the image


def from_photo(image_path: Path, mask_path: Path | None, resolution: int) -> Conditioning:
    """A real photo as training-like input: an RGBA PNG (alpha = mask) or RGB + a mask image.

    Framing like the training data: a square crop centred on the mask's bounding box whose side
    is the box's longer side x FRAMING_MARGIN (dataprep frames the person's bounding sphere with
    that margin), resized to the model's resolution. Camera: pinhole with PHOTO_FOV_DEG, and z_ref
    the distance at which a PERSON_HEIGHT_M person is framed that way. Both are assumptions
    (a photo has no recorded camera); docs/model.md states them.
    """
    image_path = Path(image_path)
    try:
        image = Image.open(image_path)
        image.load()
    except (OSError, ValueError) as error:
        raise ValueError(f"{image_path}: not a readable image ({error})") from error
    if mask_path is not None:
        try:
            mask = np.asarray(Image.open(mask_path).convert("L")) > 127
        except (OSError, ValueError) as error:
            raise ValueError(f"{mask_path}: not a readable mask image ({error})") from error
        rgb = np.asarray(image.convert("RGB"))
        if mask.shape != rgb.shape[:2]:
            raise ValueError(f"{mask_path}: mask is {mask.shape[::-1]}, image is {rgb.shape[1::-1]}")
    elif image.mode in ("RGBA", "LA") or "transparency" in image.info:
        rgba = np.asarray(image.convert("RGBA"))
        rgb, mask = rgba[..., :3], rgba[..., 3] > 127
    else:
        raise ValueError(f"{image_path}: no mask: give an RGBA PNG whose alpha marks the person, or --mask")
    if mask.sum() < 16:
        raise ValueError(f"{image_path}: the mask is empty ({int(mask.sum())} pixels): no person to reconstruct")
    rows, cols = np.nonzero(mask)
    centre = ((rows.min() + rows.max()) / 2, (cols.min() + cols.max()) / 2)
    side = max(rows.max() - rows.min() + 1, cols.max() - cols.min() + 1) * FRAMING_MARGIN
    box = (centre[1] - side / 2, centre[0] - side / 2, centre[1] + side / 2, centre[0] + side / 2)
    rgb_crop = Image.fromarray(np.where(mask[..., None], rgb, 0).astype(np.uint8)).crop(box).resize(
        (resolution, resolution), Image.Resampling.LANCZOS)
    mask_crop = np.asarray(Image.fromarray(mask.astype(np.uint8) * 255).crop(box).resize(
        (resolution, resolution), Image.Resampling.NEAREST)) > 127
    from .normalise import photo_to_condition
    condition = photo_to_condition(np.asarray(rgb_crop), mask_crop)
    fx = (resolution / 2) / np.tan(np.radians(PHOTO_FOV_DEG) / 2)
    K = torch.tensor([[fx, 0, (resolution - 1) / 2], [0, fx, (resolution - 1) / 2], [0, 0, 1]], dtype=torch.float32)
    radius = PERSON_HEIGHT_M / 2
    z_ref = FRAMING_MARGIN * radius / np.sin(np.radians(PHOTO_FOV_DEG) / 2)
    return Conditioning(image_path.stem.replace(".", "_"), torch.from_numpy(condition).permute(2, 0, 1)[None],
                        torch.from_numpy(mask_crop.astype(np.float32))[None, None], K[None],
                        torch.tensor([z_ref], dtype=torch.float32))
