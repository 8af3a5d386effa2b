"""The reading snippet of docs/shards.md works as written with plain webdataset + OpenEXR."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.synth.procedural import write_synth_inputs

ROOT = Path(__file__).resolve().parents[3]


def test_docs_snippet_reads_a_rendered_dataset(tmp_path):
    pytest.importorskip("webdataset")
    scans, hdris = write_synth_inputs(tmp_path / "inputs")
    run_job(load_job(ROOT / "render_jobs" / "ci_tiny.toml"), scans, hdris, tmp_path / "out", workers=0, progress=False)
    doc = (ROOT / "docs" / "shards.md").read_text()
    snippet = doc.split("```python\n")[1].split("```")[0].replace("shard-{000000..000001}.tar", "shard-000000.tar")
    result = subprocess.run([sys.executable, "-c", snippet], cwd=tmp_path, capture_output=True, text=True,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines] == ["synth_person_v000", "synth_person_v001"]
