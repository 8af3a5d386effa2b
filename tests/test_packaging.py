"""The project works installed, not only from its checkout: a wheel (non-editable) installed into a
folder of its own, then `dataprep demo` and `model train` run from another directory, with the
bundled job found as package data."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_installed_wheel_runs_the_demo_and_trains_from_elsewhere(tmp_path):
    source, wheels, site, work = (tmp_path / name for name in ("source", "wheels", "site", "elsewhere"))
    # A copy of the project: building a wheel writes build/ and *.egg-info beside the sources.
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".git", ".venv*", "out", "build", "*.egg-info",
                                                                 "__pycache__", ".pytest_cache"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(source)],
                   check=True, cwd=tmp_path)
    wheel = next(wheels.glob("diffhuman_toolkit-*.whl"))
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True, cwd=tmp_path)
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}

    where = subprocess.run([sys.executable, "-c", "import dataprep, model, pipeline, render_jobs, json; print(json.dumps("
                            "[m.__file__ for m in (dataprep, model, pipeline, render_jobs)]))"],
                           cwd=work, env=env, check=True, capture_output=True, text=True)
    for path in json.loads(where.stdout):
        assert Path(path).is_relative_to(site), f"{path}: imported from outside the installed copy"
    assert (site / "render_jobs" / "train_tiny.toml").is_file()
    assert (site / "model" / "configs").is_dir()

    demo = subprocess.run([str(site / "bin" / "dataprep"), "demo", "--out", "demo", "--train-steps", "2"],
                          cwd=work, env=env, capture_output=True, text=True)
    assert demo.returncode == 0, demo.stderr[-2000:]
    result = json.loads(demo.stdout)
    assert result["examples"] == 16 and result["verify_problems"] == 0 and result["training"]["steps"] == 2
    assert len(result["sampling"]["meshes"]) == 3

    train = subprocess.run([str(site / "bin" / "model"), "train", "--shards", "demo/dataset", "--config", "tiny",
                            "--out", "run", "--max-steps", "2", "--no-progress"],
                           cwd=work, env=env, capture_output=True, text=True)
    assert train.returncode == 0, train.stderr[-2000:]
    assert json.loads(train.stdout)["step"] == 2 and (work / "run" / "checkpoint.pt").is_file()
