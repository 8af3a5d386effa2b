"""Training: checkpoints, resume after kill -9, DDP under torchrun, non-finite losses, and that
the tiny config really learns on shards of the synthetic person."""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import synth_person_shards
from model import cli as model_cli
from model.config import load_config
from model.losses import TERMS
from model.checkpoint import CHECKPOINT
from model.train import NonFiniteLoss, train

ROOT = Path(__file__).resolve().parents[2]
JOB = {"seed": 3, "image": {"resolution": 64}, "camera": {"views_per_scan": 8, "pitch_jitter_deg": 5.0},
       "render": {"spp": 8}, "points": {"surface": 1024, "near_per_sigma": 512, "uniform": 128},
       "output": {"examples_per_shard": 4}}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return synth_person_shards(tmp_path_factory.mktemp("train_data"), JOB)


def _config(tmp_path, **train):
    values = {"batch_size": 2, "checkpoint_every": 2, "log_every": 1, "warmup_steps": 2, **train}
    text = "preset = \"tiny\"\n[train]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in values.items())
    path = tmp_path / "config.toml"
    path.write_text(text)
    return path


def _metrics(run: Path) -> dict[int, dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return {row["step"]: row for row in rows}  # a resumed run re-logs steps: the last one wins


def test_checkpoint_loads_with_weights_only_and_holds_everything(shards, tmp_path):
    cfg = load_config(str(_config(tmp_path)))
    train(cfg, shards, tmp_path / "run", max_steps=2, progress=False)
    state = torch.load(tmp_path / "run" / CHECKPOINT, weights_only=True)
    assert int(state["step"]) == 2
    assert {"model", "ema", "optimizer", "config", "rng_torch", "rng_numpy_keys"} <= set(state)
    assert json.loads(state["config"])["preset"] == "tiny"


def test_kill_9_then_resume_continues_the_same_curve(shards, tmp_path):
    config = _config(tmp_path, max_steps=6)
    command = [sys.executable, "-m", "model.cli", "train", "--shards", str(shards), "--config", str(config),
               "--no-progress"]
    killed = tmp_path / "killed"
    process = subprocess.Popen(command + ["--out", str(killed)], start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not (killed / CHECKPOINT).exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    saved = int(torch.load(killed / CHECKPOINT, weights_only=True)["step"])
    assert saved < 6, "the kill must land before the run finished"
    resumed = subprocess.run(command + ["--out", str(killed), "--resume"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout)["step"] == 6
    clean = tmp_path / "clean"
    subprocess.run(command + ["--out", str(clean)], check=True, capture_output=True)
    a, b = _metrics(killed), _metrics(clean)
    assert sorted(a) == sorted(b) == list(range(1, 7))
    for step in range(1, 7):
        assert a[step]["loss"] == pytest.approx(b[step]["loss"], rel=1e-4), step


def test_non_finite_loss_stops_naming_the_term_and_step(shards, tmp_path, monkeypatch):
    import model.losses as losses
    original = losses.albedo_loss
    calls = {"n": 0}

    def poisoned(predicted, target):  # the second albedo term of a step is near_albedo
        calls["n"] += 1
        value = original(predicted, target)
        return value * float("nan") if calls["n"] % 2 == 0 else value

    monkeypatch.setattr(losses, "albedo_loss", poisoned)
    with pytest.raises(NonFiniteLoss, match=r"'near_albedo'.*step 0"):
        train(load_config(str(_config(tmp_path))), shards, tmp_path / "nan", max_steps=2, progress=False)


def test_two_process_torchrun_ends_with_identical_parameters(shards, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.exists():
        pytest.skip("torchrun not installed next to this python")
    out = tmp_path / "ddp"
    out.mkdir()
    result = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", str(ROOT / "tests" / "ddp_driver.py"),
                             str(shards), str(_config(tmp_path)), str(out), "3"],
                            capture_output=True, text=True, timeout=600,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["step"] == ranks[1]["step"] == 3
    assert ranks[0]["digest"] == ranks[1]["digest"]
    assert ranks[0]["loss"] != ranks[1]["loss"]  # the ranks saw different examples


@pytest.mark.slow
def test_tiny_config_drives_every_loss_term_down(shards, tmp_path):
    steps = 400
    cfg = load_config(str(_config(tmp_path, max_steps=steps, checkpoint_every=200, log_every=1, warmup_steps=20,
                                  lr=1e-3)))
    history = []
    train(cfg, shards, tmp_path / "learn", progress=False, on_step=history.append)
    window = 40
    stuck = []
    for term in TERMS:
        first = sum(h[term] for h in history[:window]) / window
        last = sum(h[term] for h in history[-window:]) / window
        print(f"{term}: {first:.4f} -> {last:.4f} ({last / first:.2f})")
        if term == "eikonal":
            # f starts as an exact sphere SDF (|grad f| = 1, the regulariser's optimum), so it can
            # only rise as geometry and image features are learned; it must stay bounded.
            if not last < 0.5:
                stuck.append(f"eikonal grew to {last:.4f}")
        elif not last < 0.9 * first:
            stuck.append(f"{term}: {first:.4f} -> {last:.4f}")
    assert not stuck, "terms that did not go down by 10% over 400 steps: " + "; ".join(stuck)


def test_cli_train_reports_and_bad_shards_exit_2(shards, tmp_path, capsys):
    from model import cli

    assert cli.main(["train", "--shards", str(shards), "--config", str(_config(tmp_path)), "--out",
                     str(tmp_path / "cli"), "--max-steps", "1", "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["step"] == 1 and set(TERMS) <= set(report["last"])
    assert (tmp_path / "cli" / "config.json").is_file()
    assert cli.main(["train", "--shards", str(tmp_path / "nowhere"), "--config", "tiny", "--out",
                     str(tmp_path / "x"), "--no-progress"]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_deterministic_ablation_ignores_the_noisy_observations(shards, tmp_path):
    """With diffusion.deterministic the networks never see x_t: the losses do not depend on the
    noise draw, only on the image (the paper's PHORHUM-like baseline)."""
    from model.config import load_config
    from model.data import expand_shards, make_loader
    from model.diffhuman import DiffHuman
    from model.diffusion import Diffusion
    from model.losses import training_losses

    path = tmp_path / "det.toml"
    path.write_text('preset = "tiny"\n[diffusion]\ndeterministic = true\n')
    cfg = load_config(str(path))
    batch = next(iter(make_loader(expand_shards(shards), cfg, resample=True)))
    torch.manual_seed(0)
    model = DiffHuman(cfg)
    draws = [training_losses(model, batch, Diffusion(cfg.diffusion), cfg, torch.Generator().manual_seed(s))["vlb_generate"]
             for s in (1, 2)]
    assert draws[0] == draws[1]                                # generate sees no noise at all
    # Control: the same networks without the ablation see x_t, so the two seeds' t and noise differ.
    diffusion_cfg = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, deterministic=False))
    noisy = [training_losses(model, batch, Diffusion(diffusion_cfg.diffusion), diffusion_cfg,
                             torch.Generator().manual_seed(s))["vlb_generate"] for s in (1, 2)]
    assert noisy[0] != noisy[1]


def test_a_refused_run_leaves_no_folder_behind(shards, tmp_path, capsys):
    """`model train` refused for its arguments creates nothing: no shards match (refused before the
    folder is made), or the shards are at another resolution than the config's (found at the
    first batch: the folder this call made is removed). A folder that was there stays."""
    from model.data import ResolutionError

    config = _config(tmp_path)
    assert model_cli.main(["train", "--shards", str(tmp_path / "none" / "*.tar"), "--config", str(config),
                           "--out", str(tmp_path / "run_a"), "--no-progress"]) == 2
    assert not (tmp_path / "run_a").exists()
    wrong = tmp_path / "config_32.toml"
    wrong.write_text(config.read_text().replace('preset = "tiny"\n', 'preset = "tiny"\n[network]\nresolution = 32\n'))
    with pytest.raises(ResolutionError):
        train(load_config(str(wrong)), shards, tmp_path / "run_b", max_steps=1, progress=False)
    assert not (tmp_path / "run_b").exists()
    (tmp_path / "mine").mkdir()
    with pytest.raises(ResolutionError):
        train(load_config(str(wrong)), shards, tmp_path / "mine", max_steps=1, progress=False)
    assert (tmp_path / "mine").is_dir()
