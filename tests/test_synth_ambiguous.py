"""The ambiguous synthetic people (issue 6's data): identical from the front, different backs."""
import numpy as np

from dataprep.cameras import framed_camera
from dataprep.observe import observe
from dataprep.scene import build_scene
from dataprep.synth import BACK_MODES_SRGB8, write_ambiguous_scans
from dataprep.views import prepare_scan


def srgb_decode(byte):
    c = np.asarray(byte, np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_fronts_are_identical_and_backs_differ_in_colour_and_geometry(tmp_path):
    folders = [p.parent for p in write_ambiguous_scans(tmp_path)]
    assert [f.name for f in folders] == ["back_plain_blue", "back_plain_red", "back_pack_blue", "back_pack_red"]
    maps = {}
    for folder in folders:
        scan = prepare_scan(folder)
        # The same camera for all (the plain person's framing): canonicalisation centres each bbox,
        # so undo it through the recorded transform's translation to compare in one frame.
        scan.vertices = scan.vertices - scan.transform[:3, 3]
        camera = framed_camera("perspective", 96, (0.0, 0.875, 0.0), 1.0, yaw_deg=0.0)  # mid-height of 1.75 m
        maps[folder.name] = observe(build_scene(scan, camera), camera)
    ref = maps["back_plain_blue"]
    for name, m in maps.items():
        for layer in ("mask", "albedo_front", "normal_front", "depth_front"):
            np.testing.assert_array_equal(m[layer], ref[layer], err_msg=f"{name} {layer}")
    mask = ref["mask"][..., 0] > 0
    torso = mask & (np.abs(ref["albedo_back"] - srgb_decode(BACK_MODES_SRGB8["blue"])).max(-1) < 1e-3)
    assert torso.sum() > 50
    np.testing.assert_allclose(maps["back_plain_red"]["albedo_back"][torso], np.broadcast_to(
        srgb_decode(BACK_MODES_SRGB8["red"]), (torso.sum(), 3)), atol=1e-3)
    pack = maps["back_pack_blue"]["depth_back"][..., 0] - ref["depth_back"][..., 0]
    assert (pack[torso] > 0.03).mean() > 0.2      # the backpack sticks out behind the middle of the torso
    assert np.abs(pack[~torso & mask]).max() < 0.2 and (np.abs(maps["back_plain_red"]["depth_back"] - ref["depth_back"]) < 1e-6).all()
