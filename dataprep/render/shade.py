"""The shaded RGB image: path traced under the environment, background masked out."""
from __future__ import annotations

import numpy as np

from dataprep.render.cameras import Camera
from dataprep.render.samplers import check_sampler
from dataprep.render.scene import RenderScene
from dataprep.variant import mitsuba

def shade(rs: RenderScene, camera: Camera, spp: int, seed: int) -> np.ndarray:
    """(H, W, 4) float32: linear radiance premultiplied by alpha, and alpha = covered fraction.

    ``seed`` drives Mitsuba's sampler; the same scene, camera, spp and seed give the same image.
    """
    mi = mitsuba()
    import drjit as dr

    check_sampler(rs.sampler, spp)
    rs.set_camera(camera)
    image = mi.render(rs.mi_scene, rs.params, spp=int(spp), seed=dr.opaque(mi.UInt32, int(seed) & 0xFFFFFFFF))
    return np.array(image, dtype=np.float32)
