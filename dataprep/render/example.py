"""One view of one scan under one environment -> one example (layers + metadata)."""
from __future__ import annotations

import functools
import platform
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np

from dataprep.format import schema
from dataprep.render.cameras import Camera
from dataprep.render.band import BandSettings, keep_raw_band, sample_band
from dataprep.render.denoise import DenoiseSettings, denoise_example
from dataprep.inputs.hdri import Environment
from dataprep.render.observe import observe
from dataprep.inputs.scan import Scan
from dataprep.render.scene import RenderScene
from dataprep.render.shade import shade
from dataprep.render.timing import Timings
from dataprep.variant import current as current_variant
from dataprep.variant import render_threads

VERSIONED_PACKAGES = ("diffhuman-toolkit", "mitsuba", "drjit", "numpy", "trimesh", "pymeshlab", "OpenEXR", "pyoidn")


def software_versions() -> dict:
    return dict(_software_versions())


@functools.cache  # the installed versions cannot change under a running process; ~ms per lookup
def _software_versions() -> dict:
    versions = {"python": platform.python_version(), "mitsuba_variant": current_variant()}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = None
    return versions


@dataclass
class Lighting:
    """How the environment is applied to one view (recorded in the metadata)."""

    rotation_deg: float = 0.0   # about world +Y
    ev: float = 0.0             # stops on top of the HDRI's normalisation


@dataclass(frozen=True)
class Provenance:
    """What an example's metadata records about where it came from, beyond the render itself."""

    seed: int | None = None              # the seed as planned (default: the sampler's seed, its low 32 bits)
    view: dict | None = None             # the view as planned (`dataprep render`'s task, `dataprep view`'s yaw)
    job_fingerprint: str | None = None   # the render job's
    scans_root: Path | None = None       # when given, the scan's and HDRI's sources are written
    hdri_root: Path | None = None        # relative to these folders


def relative_path(path, root) -> str:
    """``path`` relative to ``root`` when it lies inside it, else as given."""
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return str(path)


def render_example(rs: RenderScene, scan: Scan, environment: Environment | None, camera: Camera,
                   lighting: Lighting, *, spp: int, seed: int, example_id: str,
                   timings: Timings | None = None, denoise: DenoiseSettings | None = None,
                   band: BandSettings | None = None, provenance: Provenance = Provenance()) -> tuple[dict, dict]:
    """Render the shaded RGB and the observation set for one camera; returns (layers, metadata),
    the metadata whole (docs/format.md, "Metadata"), ``provenance`` included.

    With ``band``, the pixels next to the silhouette get more samples once the mask is known
    (dataprep.render.band); with ``denoise``, the RGB is then denoised with the front albedo and
    normals as guides (dataprep.render.denoise)."""
    timings = timings or Timings()
    scale = 1.0
    if environment is not None:
        scale = environment.scale_for(lighting.ev)
        rs.set_environment(lighting.rotation_deg, scale)
    # RGB first: in a render worker the previous example's points and encoding run beside this one
    # (dataprep.jobs.worker), and they are over before the short geometry pass starts.
    rgba = timings.measure("shaded_rgb", shade, rs, camera, spp, seed)
    maps = observe(rs, camera, timings)
    banded = band_pixels = None
    if band is not None:
        rgba, band_pixels, banded = timings.measure("band", sample_band, rs, camera, rgba, maps["mask"][..., 0], band,
                                                    spp, seed)
    layers = {"rgb": rgba, **maps}
    denoised = None
    if denoise is not None:
        # On the renderer's own threads: the denoiser runs between two path-traced images.
        denoised = timings.measure("denoise", denoise_example, layers, denoise, render_threads(), example_id)
        if band is not None and not band.denoised:  # recorded as render.band.denoised
            layers["rgb"] = keep_raw_band(layers["rgb"], rgba, band_pixels)
    meta = {
        "schema_version": schema.SCHEMA_VERSION,
        "example_id": example_id,
        "camera": camera.to_json(),
        "scan": {"id": scan.scan_id,
                 "source": relative_path(scan.source, provenance.scans_root) if provenance.scans_root else str(scan.source),
                 "canonical_from_source": np.asarray(scan.transform).tolist(),
                 "faces": int(len(scan.faces)), "vertices": int(len(scan.vertices)), "notes": list(scan.notes)},
        "hdri": None if environment is None else {
            "id": environment.hdri_id,
            "source": (relative_path(environment.source, provenance.hdri_root) if provenance.hdri_root
                       else str(environment.source)),
            "rotation_deg": lighting.rotation_deg, "ev": lighting.ev,
            "mean_luminance": environment.mean_luminance, "normalisation": environment.normalisation,
            "scale": scale},
        "seed": int(seed if provenance.seed is None else provenance.seed),
        "render": {"spp": int(spp), "band": banded, "denoise": denoised, "sampler": rs.sampler, "integrator": "path", "hide_emitters": True, "rfilter": "box",
                   "geometry_maps": "one ray through each pixel centre; back = reversed ray from beyond "
                                    "the bounding sphere (inverted z-buffer); pixels whose rays may have "
                                    "slipped through a mesh edge traced again 1/1000 px off centre "
                                    "(docs/format.md)"},
        "background": {layer.name: layer.background for layer in schema.LAYERS},
        "software": software_versions(),
    }
    if provenance.view is not None:
        meta["view"] = provenance.view
    if provenance.job_fingerprint is not None:
        meta["job_fingerprint"] = provenance.job_fingerprint
    return layers, meta
