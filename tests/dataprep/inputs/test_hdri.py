"""HDRI loading, validation and the exposure rule, against hand-computed values and real assets."""
import numpy as np
import OpenEXR
import pytest

from dataprep.inputs.hdri import discover_hdris, load_environment, solid_angle_mean_luminance
from dataprep.inputs.scan import ScanError


def _write_exr(path, image):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.asarray(image, np.float32)}) as f:
        f.write(str(path))
    return path


def test_mean_luminance_is_solid_angle_weighted():
    # Upper half 2, lower half 0: half the sphere's solid angle, so the mean is exactly 1 in the
    # limit; with 2 rows the sine weights of the two rows are equal, so again exactly 1.
    image = np.zeros((2, 4, 3))
    image[0] = 2.0
    assert solid_angle_mean_luminance(image) == pytest.approx(1.0)
    # A bright row at the pole counts less than the same row at the equator (weights sin(theta)).
    h = 90
    pole, equator = np.zeros((h, 2 * h, 3)), np.zeros((h, 2 * h, 3))
    pole[0], equator[h // 2] = 1.0, 1.0
    ratio = solid_angle_mean_luminance(pole) / solid_angle_mean_luminance(equator)
    assert ratio == pytest.approx(np.sin(0.5 * np.pi / h) / np.sin((h // 2 + 0.5) * np.pi / h))
    # Luminance weights are Rec. 709.
    green = np.zeros((2, 4, 3))
    green[..., 1] = 1.0
    assert solid_angle_mean_luminance(green) == pytest.approx(0.7152)


def test_exposure_scale_is_normalisation_times_two_to_the_ev(tmp_path):
    env = load_environment(_write_exr(tmp_path / "c.exr", np.full((8, 16, 3), 4.0)))
    assert env.scale_for(0.0) == pytest.approx(0.25)
    assert env.scale_for(-1.0) == pytest.approx(0.125)


@pytest.mark.parametrize("name, expected", [
    ("studio_small_03_1k.hdr", (3000, 4000)),    # SOURCES.md: values up to ~3.6e3
    ("potsdamer_platz_1k.hdr", (5, 50)),
])
def test_shared_hdris_load_and_normalise(assets, name, expected):
    env = load_environment(assets / "hdri" / name)
    assert env.radiance.shape == (512, 1024, 3)
    assert expected[0] < env.radiance.max() < expected[1]
    # After normalisation both maps have the same mean luminance, whatever their peak.
    assert solid_angle_mean_luminance(env.radiance * env.normalisation) == pytest.approx(1.0)


def test_bad_hdris_name_the_file_and_the_reason(tmp_path):
    cases = {
        "missing.exr": ("does not exist", None),
        "garbage.hdr": ("unreadable", b"#?RADIANCE\nthis is not an image\n"),
        "truncated.exr": ("unreadable", "truncate"),
        "nan.exr": ("NaN", np.where(np.eye(8, 16)[..., None] > 0, np.nan, 1.0) * np.ones((8, 16, 3))),
        "square.exr": ("twice as wide", np.ones((8, 8, 3))),
        "negative.exr": ("negative", -np.ones((8, 16, 3))),
        "black.exr": ("black", np.zeros((8, 16, 3))),
        "image.png": ("must be one of", b"\x89PNG"),
    }
    for name, (reason, content) in cases.items():
        path = tmp_path / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        elif isinstance(content, str):
            _write_exr(path, np.ones((64, 128, 3)))
            path.write_bytes(path.read_bytes()[:400])
        elif content is not None:
            _write_exr(path, content)
        with pytest.raises(ScanError, match=reason) as error:
            load_environment(path)
        assert name in str(error.value)


def test_discovery_finds_exr_and_hdr_sorted(tmp_path):
    for name in ("b.hdr", "a.exr", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in discover_hdris(tmp_path)] == ["a.exr", "b.hdr"]
    with pytest.raises(ScanError, match="does not exist"):
        discover_hdris(tmp_path / "nope")
