"""The shared third-party assets (spot OBJ+MTL, CesiumMan GLB, two Poly Haven HDRIs) load and
render into complete, plausible examples."""
import json

import numpy as np
import pytest

from dataprep.format.exr import read_example
from dataprep.format.schema import OBSERVATION_CHANNELS, observation_set
from dataprep.render.views import ViewSettings, render_scan_file

SCANS = {"spot": "spot/spot_triangulated.obj", "CesiumMan": "CesiumMan/CesiumMan.glb"}
HDRIS = ("studio_small_03_1k.hdr", "potsdamer_platz_1k.hdr")


@pytest.mark.parametrize("scan", sorted(SCANS))
@pytest.mark.parametrize("hdri", HDRIS)
def test_asset_renders_a_complete_example(assets, tmp_path, scan, hdri):
    settings = ViewSettings(resolution=64, spp=16)
    render_scan_file(assets / "scans" / SCANS[scan], assets / "hdri" / hdri, tmp_path, [0.0, 120.0], settings)
    for k in range(2):
        layers = read_example(tmp_path / f"{scan}_v{k:03d}.exr")
        meta = json.loads((tmp_path / f"{scan}_v{k:03d}.json").read_text())
        mask = layers["mask"][..., 0] > 0
        assert 0.05 < mask.mean() < 0.9
        assert observation_set(layers).shape == (64, 64, OBSERVATION_CHANNELS)
        rgb = layers["rgb"]
        assert np.isfinite(rgb).all() and (rgb >= 0).all()
        # Exposure normalisation: both HDRIs (peaks 12 and 3,600) give radiance of order 1.
        interior = rgb[..., 3] == 1
        assert 0.02 < rgb[..., :3][interior].mean() < 5.0, meta["hdri"]
        for side in ("front", "back"):
            albedo = layers[f"albedo_{side}"][mask]
            assert (albedo >= 0).all() and (albedo <= 1).all() and albedo.max() > 0.05
            assert (layers[f"depth_{side}"][mask] > 0).all()
        assert (layers["depth_back"][mask] >= layers["depth_front"][mask] - 1e-6).all()
        assert meta["scan"]["id"] == scan and meta["hdri"]["id"] == hdri.rsplit(".", 1)[0]
