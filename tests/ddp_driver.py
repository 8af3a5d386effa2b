"""Run by tests/model/test_train.py under `torchrun --nproc_per_node 2`: trains a few steps with DDP
(gloo on the CPU) and writes each rank's parameter digest to OUT/rank<r>.json."""
import json
import sys
from pathlib import Path

# The project root before this folder: run as a script, tests/ is sys.path[0], and its dataprep/
# and model/ test folders would stand in for the packages of the same names.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.config import load_config  # noqa: E402
from model.train import train  # noqa: E402

shards, config, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
losses = []
result = train(load_config(config), shards, out, max_steps=int(sys.argv[4]), progress=False, device="cpu",
               on_step=lambda record: losses.append(record["loss"]))
(out / f"rank{result['rank']}.json").write_text(json.dumps({"digest": result["param_sha256"], "step": result["step"],
                                                             "loss": losses}))
