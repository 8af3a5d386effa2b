"""Render views of one scan under one HDRI into a folder of examples (EXR + JSON + PNG).

This is the single-scan path used by `dataprep view` and `dataprep demo`. The scene is built once per scan and each
view only moves the camera and the environment, so kernels compile once.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from dataprep.render.cameras import framed_camera
from dataprep.render.band import BandSettings
from dataprep.render.denoise import DenoiseSettings
from dataprep.render.example import Lighting, Provenance, render_example
from dataprep.format.exr import write_example
from dataprep.inputs.hdri import Environment, load_environment
from dataprep.format.preview import write_contact_sheet
from dataprep.inputs.scan import Scan
from dataprep.inputs.prepare import prepare_scan
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.render.samplers import DEFAULT_SAMPLER, check_sampler
from dataprep.render.timing import Timings


@dataclass
class ViewSettings:
    """Settings of a small single-scan render (each field's unit in its comment)."""

    resolution: int = 256            # pixels, square images
    camera: str = "perspective"      # "perspective" or "orthographic"
    fov_deg: float = 30.0            # horizontal field of view (perspective)
    margin: float = 1.05             # bounding sphere radius x margin fills the narrower image side
    pitch_deg: float = 0.0           # camera elevation
    spp: int = 64                    # samples per pixel of the shaded RGB
    sampler: str = DEFAULT_SAMPLER   # Mitsuba sampler of the shaded RGB (dataprep.render.samplers.SAMPLERS)
    seed: int = 0                    # base seed; view k uses seed + k
    max_faces: int | None = None     # decimate to this face budget (None: keep all faces)
    target_height: float | None = None  # metres; None keeps the scan's own (metric) height
    compression: str = "zip"         # EXR compression (lossless only)
    denoise: str = DenoiseSettings.denoise           # "oidn": denoise the RGB with the maps as guides
    denoise_quality: str = DenoiseSettings.quality   # OIDN filter quality
    keep_noisy: bool = DenoiseSettings.keep_noisy    # with denoise: keep the raw RGB as the layer rgb_noisy
    band_width: int = BandSettings.width   # px from the silhouette whose pixels get band_spp more samples
    band_spp: int = BandSettings.spp       # extra samples per band pixel (dataprep.render.band)
    band_denoised: bool = BandSettings.denoised  # with denoise: the band takes the denoiser's output, not its raw samples

    @property
    def denoise_settings(self) -> DenoiseSettings | None:
        return DenoiseSettings.chosen(self.denoise, self.denoise_quality, self.keep_noisy)

    @property
    def band_settings(self) -> BandSettings | None:
        return BandSettings.chosen(self.band_width, self.band_spp, self.band_denoised)


def camera_for(scan_radius: float, yaw_deg: float, settings: ViewSettings):
    # Canonical scans are centred at the origin (canonical.py), so the camera orbits it.
    return framed_camera(settings.camera, settings.resolution, (0.0, 0.0, 0.0), scan_radius, yaw_deg=yaw_deg,
                         pitch_deg=settings.pitch_deg, fov_deg=settings.fov_deg, margin=settings.margin)


def render_views(scan: Scan, environment: Environment | None, out: Path, yaws_deg: list[float],
                 settings: ViewSettings, lighting: Lighting | None = None, previews: bool = True) -> Timings:
    """Write `<scan_id>_vNNN.{exr,json,png}` for each yaw into `out`; returns the timings."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings = Timings()
    _, radius = bounding_sphere(scan.vertices)
    first = camera_for(radius, yaws_deg[0], settings)
    # Without an HDRI the scan is lit by a uniform white environment of radiance 1.
    check_sampler(settings.sampler, settings.spp)  # before the scene build
    rs = timings.measure("scene_load", build_scene, scan, first, environment,
                         constant_radiance=None if environment else 1.0, sampler=settings.sampler)
    for k, yaw in enumerate(yaws_deg):
        example_id = f"{scan.scan_id}_v{k:03d}"
        camera = camera_for(radius, yaw, settings)
        view = {"index": k, "yaw_deg": yaw, "pitch_deg": settings.pitch_deg}
        layers, meta = render_example(rs, scan, environment, camera, lighting or Lighting(),
                                      spp=settings.spp, seed=settings.seed + k, example_id=example_id,
                                      timings=timings, denoise=settings.denoise_settings, band=settings.band_settings,
                                      provenance=Provenance(view=view))
        timings.measure("exr_write", write_example, out / f"{example_id}.exr", layers, settings.compression)
        (out / f"{example_id}.json").write_text(json.dumps(meta, indent=1))
        if previews:
            write_contact_sheet(out / f"{example_id}.png", layers)
    return timings


def render_scan_file(scan_path: Path, hdri_path: Path | None, out: Path, yaws_deg: list[float],
                     settings: ViewSettings) -> Timings:
    scan = prepare_scan(scan_path, settings.max_faces, settings.target_height)
    environment = load_environment(hdri_path) if hdri_path else None
    return render_views(scan, environment, out, yaws_deg, settings)
