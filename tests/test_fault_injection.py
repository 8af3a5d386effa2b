"""The test-sized fault-injection job (issue 15; the full one: docs/reliability.md): 40 inputs with
a bad one of every kind, killed with SIGKILL three times and resumed, a scan changed between two
runs. Thresholds, stated before the run: no good example lost, every bad input reported by name
with the expected reason and nothing else, the changed scan refused (exit 2, naming it and its
shard), and the final shards (the re-rendered one too) byte-identical to an uninterrupted run."""
from __future__ import annotations

from experiments.fault_injection import run


def test_fault_injection_test_size(tmp_path):
    result = run(tmp_path / "faults", size="test", seed=0, log=lambda *_: None)
    assert result["good_examples_lost"] == 0 and result["unexpected_examples"] == 0
    assert result["examples_present"] == result["examples_expected"] == 2 * result["good_scans"]
    assert result["bad_reported_correctly"] == result["bad_injected"], result["bad_missed"]
    assert result["reported_but_not_injected"] == []
    assert sum(k["killed"] for k in result["kills"]) >= 2          # kills land while the job runs
    changed = result["changed_scan"]
    assert changed["exit_code"] == 2 and changed["names_file_and_shard"], changed
    assert changed["shards_unchanged_by_the_refused_run"]
    assert set(changed["rerendered_by_completed_runs"]) <= {changed["shard"]}   # only that shard, if any run saw it
    assert result["datasets_identical"] and result["shards"] == result["shards_identical_to_uninterrupted"]
    assert result["verify_problems"] == 0
    assert result["exit_codes"] == {"final": 1, "resume": 1, "uninterrupted": 1}   # the bad scans' failures
