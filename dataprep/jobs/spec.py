"""Declarative render jobs (``render_jobs/*.toml``), validated once at the edge.

A job spec plus the input folders fully determine the dataset. Every field is documented where
it is declared; an unknown section or key, or a value of the wrong type or range, is a JobError
that names the file and the key.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dataprep.render import band
from dataprep.render.band import BandSettings
from dataprep.render.denoise import DENOISERS, QUALITIES, DenoiseSettings, check_request, check_resolution
from dataprep.render.points import PointSettings
from dataprep.format.schema import LAYERS, LOSSLESS_COMPRESSIONS, OPTIONAL_LAYERS
from dataprep.format.toml_tables import TableError, fill, read_toml
from dataprep.render.samplers import DEFAULT_SAMPLER, SAMPLERS, check_sampler


class JobError(ValueError):
    def __init__(self, path, key: str, reason: str):
        self.path, self.key = Path(path), key
        super().__init__(f"{path}: {key}: {reason}")


@dataclass(frozen=True)
class ImageSpec:
    resolution: int = 256            # pixels; images are square


@dataclass(frozen=True)
class CameraSpec:
    model: str = "perspective"       # "perspective" or "orthographic"
    views_per_scan: int = 8          # view k has yaw yaw_span_deg k / views_per_scan (+ jitter); yaw 0 = front
    yaw_span_deg: float = 360.0      # arc the views are spread over: 360 = all round, 0 = every view at the front
    yaw_jitter_deg: float = 10.0     # uniform in [-j, j] added to each view's yaw
    pitch_deg: float = 0.0           # mean camera elevation
    pitch_jitter_deg: float = 10.0   # uniform in [-j, j] added to the pitch
    roll_jitter_deg: float = 0.0     # uniform in [-j, j] image rotation about the optical axis
    fov_deg: tuple[float, float] = (25.0, 35.0)  # horizontal field of view, uniform in [min, max] (perspective)
    margin: float = 1.05             # the scan's bounding sphere x margin just fits the image


@dataclass(frozen=True)
class RenderSpec:
    spp: int = 64                    # samples per pixel of the shaded RGB (a full grid with multijitter)
    max_depth: int = 8               # path length limit of the path tracer
    sampler: str = DEFAULT_SAMPLER   # "multijitter" (stratified) or "independent" (dataprep.render.samplers)
    denoise: str = DenoiseSettings.denoise           # "oidn": Open Image Denoise on the RGB, guided by the maps
    denoise_quality: str = DenoiseSettings.quality   # OIDN filter quality: "high", "balanced" or "fast"
    keep_noisy: bool = DenoiseSettings.keep_noisy    # with denoise: also keep the raw RGB as the layer rgb_noisy
    band_width: int = BandSettings.width   # px from the silhouette whose pixels get band_spp more samples (0: none)
    band_spp: int = BandSettings.spp       # extra samples per band pixel (dataprep.render.band)
    band_denoised: bool = BandSettings.denoised  # with denoise: the band takes the denoiser's output, not its raw samples

    def validate(self) -> "RenderSpec":
        check_sampler(self.sampler, self.spp)
        check_request(self.denoise, self.denoise_quality, self.keep_noisy)
        band.check_request(self.band_width, self.band_spp, self.sampler, self.band_denoised, self.denoise)
        return self

    @property
    def band_settings(self) -> BandSettings | None:
        return BandSettings.chosen(self.band_width, self.band_spp, self.band_denoised)

    @property
    def denoise_settings(self) -> DenoiseSettings | None:
        return DenoiseSettings.chosen(self.denoise, self.denoise_quality, self.keep_noisy)


@dataclass(frozen=True)
class LightingSpec:
    hdri: str = "random"             # per view: "random" (seeded) or "cycle" (view k uses HDRI k mod n)
    rotation: str = "random"         # "random": uniform in [0, 360) about +Y; "fixed": rotation_deg
    rotation_deg: float = 0.0        # used when rotation = "fixed"
    ev: float = 0.0                  # stops on top of each HDRI's normalisation (docs/format.md)
    ev_jitter: float = 0.5           # uniform in [-j, j] stops added per view


@dataclass(frozen=True)
class ScansSpec:
    max_faces: int = 0               # decimate scans above this many faces; 0 keeps every face
    target_height_m: float = 0.0     # rescale every scan to this height; 0 keeps its own height


@dataclass(frozen=True)
class OutputSpec:
    examples_per_shard: int = 64     # shards hold whole scans: max(1, this // views_per_scan) scans each
    compression: str = "zip"         # EXR compression; lossless only: none, rle, zips, zip, piz


@dataclass(frozen=True)
class JobSpec:
    seed: int = 0                    # every example's seed derives from (seed, scan id, view index)
    image: ImageSpec = field(default_factory=ImageSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    render: RenderSpec = field(default_factory=RenderSpec)
    lighting: LightingSpec = field(default_factory=LightingSpec)
    scans: ScansSpec = field(default_factory=ScansSpec)
    points: PointSettings = field(default_factory=PointSettings)
    output: OutputSpec = field(default_factory=OutputSpec)

    @property
    def scans_per_shard(self) -> int:
        return max(1, self.output.examples_per_shard // self.camera.views_per_scan)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def shard_memory_estimate(self) -> int:
        """Bytes one worker holds for this job's shards beyond what its scans cost: the examples of
        a shard are kept encoded until the shard is written, and a few more are being rendered
        (float32 layers) and sampled. Encoded sizes are taken as a quarter of the uncompressed EXR
        and 24 bytes per point, above what paper_512's examples take (docs/performance.md,
        "Decoding within a memory budget"), so a job is refused only when it cannot fit; a shard
        that still outgrows its worker fails scan by scan under the worker's memory limit."""
        pixels = self.image.resolution ** 2
        layers = LAYERS + OPTIONAL_LAYERS
        stored = pixels * sum(len(l.channels) * np.dtype(l.dtype).itemsize for l in layers) // 4
        rendering = pixels * sum(len(l.channels) for l in layers) * 4
        points = self.points.surface + self.points.near
        per_shard = self.scans_per_shard * self.camera.views_per_scan
        return per_shard * (stored + 24 * points) + 4 * (rendering + 200 * points)

    def fingerprint(self) -> str:
        """sha256 of the canonical JSON of every field (defaults included), except the keys of
        ADDED_LATER while they hold their defaults: a job that leaves them alone renders what a job
        written before they existed renders, so its datasets keep their fingerprint and resume
        (docs/jobs.md, "Determinism")."""
        fields = self.to_dict()
        for (section, key), default in ADDED_LATER.items():
            if fields[section][key] == default:
                del fields[section][key]
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()


# (section, key) -> its default; see JobSpec.fingerprint.
ADDED_LATER = {("render", "denoise"): DenoiseSettings.denoise, ("render", "denoise_quality"): DenoiseSettings.quality,
               ("render", "keep_noisy"): DenoiseSettings.keep_noisy, ("render", "band_width"): BandSettings.width,
               ("render", "band_spp"): BandSettings.spp, ("render", "band_denoised"): BandSettings.denoised}


CHOICES = {
    ("camera", "model"): ("perspective", "orthographic"),
    ("lighting", "hdri"): ("random", "cycle"),
    ("lighting", "rotation"): ("random", "fixed"),
    ("output", "compression"): LOSSLESS_COMPRESSIONS,
    ("render", "sampler"): SAMPLERS,
    ("render", "denoise"): DENOISERS,
    ("render", "denoise_quality"): QUALITIES,
}
POSITIVE = {("image", "resolution"), ("camera", "views_per_scan"), ("render", "spp"), ("render", "max_depth"),
            ("camera", "margin"), ("output", "examples_per_shard")}
# Upper bounds where a larger value would exhaust memory or time long before it made sense: a shard's
# examples are held in memory until it is written, and one scan's views all go into one shard.
UPPER = {("image", "resolution"): 8192, ("camera", "views_per_scan"): 4096, ("render", "spp"): 1 << 16,
         ("render", "band_spp"): 1 << 16, ("render", "band_width"): 8192,
         ("render", "max_depth"): 1024, ("output", "examples_per_shard"): 100_000,
         ("points", "surface"): 10_000_000, ("points", "near_per_sigma"): 10_000_000, ("points", "uniform"): 10_000_000}
NON_NEGATIVE = {("camera", "yaw_span_deg"), ("camera", "yaw_jitter_deg"), ("camera", "pitch_jitter_deg"), ("camera", "roll_jitter_deg"),
                ("lighting", "ev_jitter"), ("scans", "max_faces"), ("scans", "target_height_m"),
                ("render", "band_width"), ("render", "band_spp")}


def _where(error: TableError) -> str:
    """A key as job errors write it: `[section] key`, `[section]`, a top-level key, or `file`."""
    if not error.key:
        return "file"
    if error.is_table:
        return f"[{'.'.join(error.key)}]"
    return error.key[0] if len(error.key) == 1 else f"[{error.key[0]}] {'.'.join(error.key[1:])}"


def _check_range(key: tuple[str, ...], converted, value) -> None:
    if len(key) != 2:
        return
    choices = CHOICES.get(key)
    if choices and converted not in choices:
        raise TableError(key, f"{converted!r} is not one of {', '.join(choices)}")
    numbers = converted if isinstance(converted, tuple) else (converted,)
    if key in POSITIVE and any(v <= 0 for v in numbers):
        raise TableError(key, f"must be positive, got {value!r}")
    if key in NON_NEGATIVE and any(v < 0 for v in numbers):
        raise TableError(key, f"must not be negative, got {value!r}")
    if key in UPPER and any(v > UPPER[key] for v in numbers):
        raise TableError(key, f"must be at most {UPPER[key]:,}, got {value!r}")


def parse_job(data: dict, path: Path | str = "<job>") -> JobSpec:
    try:
        job = fill(JobSpec, data, check=_check_range)
    except TableError as error:
        raise JobError(path, _where(error), error.reason) from error
    low, high = job.camera.fov_deg
    if not 0 < low <= high < 180:
        raise JobError(path, "[camera] fov_deg", f"needs 0 < min <= max < 180, got {list(job.camera.fov_deg)}")
    if abs(job.camera.pitch_deg) + job.camera.pitch_jitter_deg >= 90:
        raise JobError(path, "[camera] pitch_deg", "pitch plus its jitter must stay within (-90, 90)")
    try:
        check_resolution(job.render.denoise, job.image.resolution)
    except ValueError as error:
        raise JobError(path, "[image] resolution", str(error)) from error
    return job


def load_job(path: Path) -> JobSpec:
    try:
        data = read_toml(path)
    except TableError as error:
        raise JobError(path, "file", error.reason) from error
    return parse_job(data, path)
