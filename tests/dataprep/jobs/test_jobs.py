"""Job specs: the shipped files parse, defaults equal default.toml, and every mistake names the
file and the key."""
from pathlib import Path

import pytest

from dataprep.jobs.spec import JobError, JobSpec, load_job

JOBS = Path(__file__).resolve().parents[3] / "render_jobs"


def test_default_toml_is_exactly_the_built_in_defaults():
    assert load_job(JOBS / "default.toml") == JobSpec()


def test_shipped_jobs_parse_and_paper_scale_adds_up():
    names = sorted(p.stem for p in JOBS.glob("*.toml"))
    assert {"default", "ci_tiny", "paper_512"} <= set(names)
    for name in names:
        load_job(JOBS / f"{name}.toml")
    paper = load_job(JOBS / "paper_512.toml")
    assert paper.image.resolution == 512
    assert 440_000 <= 5_900 * paper.camera.views_per_scan <= 460_000  # the paper's ~450K from ~5.9K scans


@pytest.mark.parametrize("text, key, reason", [
    ("[imgae]\nresolution = 64\n", "imgae", "unknown section"),
    ("[image]\nresolutoin = 64\n", "[image] resolutoin", "unknown key"),
    ("[image]\nresolution = \"64\"\n", "[image] resolution", "expected an integer"),
    ("[image]\nresolution = 0\n", "[image] resolution", "must be positive"),
    ("[camera]\nmodel = \"fisheye\"\n", "[camera] model", "not one of"),
    ("[camera]\nfov_deg = [40, 20]\n", "[camera] fov_deg", "min <= max"),
    ("[camera]\npitch_deg = 85\npitch_jitter_deg = 10\n", "[camera] pitch_deg", "within"),
    ("[output]\ncompression = \"dwaa\"\n", "[output] compression", "not one of"),
    ("[points]\nsigmas_m = [0.01, -1]\n", "[points]", "sigmas_m"),
    ("[lighting]\nev_jitter = -1\n", "[lighting] ev_jitter", "must not be negative"),
    ("seed = 1.5\n", "seed", "expected an integer"),
    ("[camera]\nyaw_jitter_deg = nan\n", "[camera] yaw_jitter_deg", "must be a finite number, got nan"),
    ("[lighting]\nev = inf\n", "[lighting] ev", "must be a finite number, got inf"),
    ("[lighting]\nrotation_deg = -nan\n", "[lighting] rotation_deg", "must be a finite number"),
    ("[image\n", "file", "not valid TOML"),
])
def test_bad_job_names_file_and_key(tmp_path, text, key, reason):
    path = tmp_path / "bad_job.toml"
    path.write_text(text)
    with pytest.raises(JobError) as error:
        load_job(path)
    message = str(error.value)
    assert "bad_job.toml" in message and key in message and reason in message, message


def test_missing_job_file(tmp_path):
    with pytest.raises(JobError, match="nope.toml: file: cannot read"):
        load_job(tmp_path / "nope.toml")


def test_multijitter_needs_a_full_grid_of_samples_the_independent_sampler_does_not():
    # Mitsuba's multijitter would silently render 72 samples for spp = 65 while the metadata says 65.
    with pytest.raises(JobError, match=r"\[render\].*spp = 65.*would take 72 samples; use 64 or 72"):
        load_job_text("[render]\nspp = 65\n")
    assert load_job_text("[render]\nspp = 65\nsampler = \"independent\"\n").render.spp == 65
    with pytest.raises(JobError, match=r"\[render\] sampler.*'sobol' is not one of multijitter, independent"):
        load_job_text("[render]\nsampler = \"sobol\"\n")


def test_fingerprint_changes_with_any_field():
    base = JobSpec()
    changed = load_job_text("[render]\nspp = 81\n")
    assert base.fingerprint() != changed.fingerprint()
    assert base.fingerprint() == JobSpec().fingerprint()


def load_job_text(text):
    from dataprep.jobs.spec import parse_job
    import tomllib
    return parse_job(tomllib.loads(text))
