"""The ambiguous synthetic people (issue 6's data): identical from the front, different backs."""
import numpy as np

from dataprep.render.cameras import framed_camera
from dataprep.render.observe import observe
from dataprep.render.scene import bounding_sphere, build_scene
from dataprep.synth.procedural import BACK_MODES_SRGB8, write_ambiguous_scans
from dataprep.inputs.prepare import prepare_scan


def srgb_decode(byte):
    c = np.asarray(byte, np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_fronts_are_identical_and_backs_differ_in_colour_and_geometry(tmp_path):
    folders = [p.parent for p in write_ambiguous_scans(tmp_path)]
    assert [f.name for f in folders] == ["back_plain_blue", "back_plain_red", "back_pack_blue", "back_pack_red"]
    maps, scans = {}, {}
    for folder in folders:
        scans[folder.name] = scan = prepare_scan(folder)
        centre, radius = bounding_sphere(scan.vertices)
        # The framing the renderer gives each person (bounding sphere of the canonical scan).
        camera = framed_camera("perspective", 96, centre, radius, yaw_deg=0.0)
        maps[folder.name] = observe(build_scene(scan, camera), camera)
    # The hair bun gives every person the same bounding box, hence the same canonical frame and
    # framing: a backpack that moved the box would change the front image.
    for name, scan in scans.items():
        np.testing.assert_array_equal(scan.transform, scans["back_plain_blue"].transform, err_msg=name)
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


def test_fronts_stay_identical_at_the_training_jitter_extremes(tmp_path):
    """render_jobs/ambiguity_train.toml jitters yaw by +-8 and pitch by +-4 degrees: at the
    corners of that range the backpack and the bun must still be hidden."""
    folders = [p.parent for p in write_ambiguous_scans(tmp_path)]
    scans = {f.name: prepare_scan(f) for f in folders}
    centre, radius = bounding_sphere(scans["back_plain_blue"].vertices)
    for yaw in (-8.0, 8.0):
        for pitch in (-4.0, 4.0):
            camera = framed_camera("perspective", 64, centre, radius, yaw_deg=yaw % 360.0, pitch_deg=pitch)
            ref = observe(build_scene(scans["back_plain_blue"], camera), camera)
            for name in ("back_pack_red",):
                other = observe(build_scene(scans[name], camera), camera)
                for layer in ("mask", "albedo_front", "normal_front", "depth_front"):
                    np.testing.assert_array_equal(other[layer], ref[layer], err_msg=f"{name} {layer} yaw {yaw} pitch {pitch}")
                assert np.abs(other["depth_back"] - ref["depth_back"]).max() > 0.05   # the pack is there, behind
