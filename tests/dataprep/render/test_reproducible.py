"""The same inputs and settings give bit-identical examples, in another process too."""
import subprocess
import sys

from dataprep.synth.procedural import write_synth_inputs


def test_two_processes_render_bit_identical_examples(tmp_path):
    scans, hdris = write_synth_inputs(tmp_path / "in")
    outputs = []
    for run in ("a", "b"):
        out = tmp_path / run
        subprocess.run([sys.executable, "-m", "dataprep.cli", "view", "--scan", str(scans / "synth_person"),
                        "--hdri", str(hdris / "synth_sky.exr"), "--out", str(out), "--resolution", "48",
                        "--spp", "8", "--views", "2", "--seed", "5"], check=True, capture_output=True)
        outputs.append(out)
    for name in ("synth_person_v000.exr", "synth_person_v001.exr", "synth_person_v001.json"):
        assert (outputs[0] / name).read_bytes() == (outputs[1] / name).read_bytes(), name
    # Different views of the same run do differ (the check is not comparing empty files).
    assert (outputs[0] / "synth_person_v000.exr").read_bytes() != (outputs[0] / "synth_person_v001.exr").read_bytes()
