"""The test-sized fault-injection job (issues 15 and 23; the full one: docs/reliability.md): 40 inputs
with a bad one of every kind (issue 15's malformed files; issue 23's files outside the scan folder,
a GLB declaring 1e9 vertices, 1,200-level folder trees), two good scans with names no USTAR header
holds, stopped three times by SIGKILL and once each by SIGINT and SIGTERM sent to its process group
and resumed, a scan changed between two runs, a second render on a running one's folder, a full
disk (a small tmpfs, as root), and two memory jobs (a 12000² texture under --worker-memory 1, an
8192x4096 HDRI under the default budget; 16384x8192 at full size).

Thresholds, stated before the run: no good example lost anywhere, every bad input reported by name
with the expected reason and nothing else, each interruption exits 128 + signal within seconds with
one line and records no failure, the changed scan refused (exit 2, naming it and its shard), the
second render refused (exit 2, naming the first's pid) touching nothing, the full disk stopped in
one line naming the path and resumed to the reference, and the final shards (the re-rendered one
too) byte-identical to an uninterrupted run."""
from __future__ import annotations

import os
import signal

from experiments.bad_inputs import remove_deep_tree
from experiments.fault_injection import run


def test_fault_injection_test_size(tmp_path):
    try:
        result = run(tmp_path / "faults", size="test", seed=0, log=lambda *_: None)
    finally:
        # pytest's clean-up of tmp_path (shutil.rmtree) cannot remove 1,200-level trees; run() removes
        # them itself, this is for a run that stopped half-way.
        for tree in ("scans/deep_tree", "hdri/deep_tree"):
            remove_deep_tree(tmp_path / "faults" / "inputs" / tree)
    # Every threshold is checked and every one that fails is listed (one kind failing must not
    # hide another's result).
    problems = []

    def check(ok, what, detail=None):
        if not ok:
            problems.append(f"{what}: {detail}" if detail is not None else what)

    check(result["good_examples_lost"] == 0 and result["unexpected_examples"] == 0, "main job: good examples lost",
          (result["good_examples_lost"], result["unexpected_examples"]))
    check(result["examples_present"] == result["examples_expected"] == 2 * result["good_scans"], "main job: examples",
          (result["examples_present"], result["examples_expected"]))
    check(all(e["examples_present"] == 2 for e in result["long_names"].values()), "long names", result["long_names"])
    for entry in result["bad"]:
        check(entry["reported_correctly"], f"bad input {entry['fault']} ({entry['input']} {entry['name']}) not reported "
                                           f"as {entry['outcome']} with {entry['words']!r}", entry["reported_as"])
    check(result["reported_but_not_injected"] == [], "reported but not injected", result["reported_but_not_injected"])
    check(sum(k["killed"] for k in result["kills"]) >= 2, "SIGKILLs landed", result["kills"])   # while the job runs
    check(all(k["failures_not_injected"] == [] for k in result["kills"]), "failures after a SIGKILL", result["kills"])
    interrupts = [s for s in result["interrupts"] if s["landed"]]
    check({s["signal"] for s in interrupts} == {"SIGINT", "SIGTERM"}, "SIGINT and SIGTERM landed", result["interrupts"])
    for stop in interrupts:
        check(stop["exit_code"] == 128 + getattr(signal, stop["signal"]), f"{stop['signal']}: exit code", stop)
        check(stop["message_ok"] and not stop["traceback"], f"{stop['signal']}: one line, no traceback", stop)
        check(stop["seconds_to_exit"] < 5, f"{stop['signal']}: seconds to exit", stop)
        check(stop["failures_not_injected"] == [], f"{stop['signal']}: the interrupted example became a failure", stop)
    changed = result["changed_scan"]
    check(changed["exit_code"] == 2 and changed["names_file_and_shard"], "changed scan refused", changed)
    check(changed["shards_unchanged_by_the_refused_run"], "the refused run touched shards", changed)
    # Only that shard is re-rendered, if any run saw it.
    check(set(changed["rerendered_by_completed_runs"]) <= {changed["shard"]}, "re-rendered shards", changed)
    check(result["datasets_identical"] and result["shards"] == result["shards_identical_to_uninterrupted"],
          "shards byte-identical to the uninterrupted run", (result["shards_identical_to_uninterrupted"], result["shards"]))
    check(result["resume_converged"] and result["verify_problems"] == 0, "resume converged, verify clean",
          result["verify_problems"])
    check(result["exit_codes"] == {"final": 1, "resume": 1, "uninterrupted": 1}, "exit codes (the bad scans' failures)",
          result["exit_codes"])

    second = result["concurrent_render"]
    check(second["first_still_running"], "the uninterrupted run ended before the second was tried: make it longer")
    check(second["second_exit_code"] == 2 and second["names_pid"] and second["one_line"], "second render refused", second)
    check(second["files_touched_by_the_second"] == [] and second["lock_unchanged"], "the second render touched files", second)

    disk = result["full_disk"]
    if os.geteuid() == 0:
        check("skipped" not in disk or disk["skipped"].startswith("mount -t tmpfs failed"), "full disk skipped as root", disk)
    if "skipped" not in disk:
        check(disk["exit_code"] == 2 and disk["one_line"] and not disk["traceback"], "full disk: exit 2, one line", disk)
        check(disk["names_path"] and disk["says_resume"], "full disk: the line names the path and the resume", disk)
        check(disk["shards_kept"] < disk["shards"] and disk["kept_identical_to_reference"], "full disk: kept shards", disk)
        # Stopped at once: before, every remaining shard was rendered and then lost at write.
        check(disk["stopped_fraction_of_reference_time"] < 0.85, "full disk: not stopped at once", disk)
        check(disk["resume_exit_code"] == 1 and disk["identical_to_reference"] and disk["examples_lost"] == 0,
              "full disk: the resume equals the reference", disk)
        check(disk["partials_left"] == [] and disk["verify_problems"] == 0, "full disk: partials or problems", disk)

    for name, side in result["memory"].items():
        check(side["manifest"] and side["exit_code"] in (0, 1), f"memory job {name}: manifest and exit", side)
        check(side["good_examples_lost"] == 0 and side["unexpected_examples"] == 0, f"memory job {name}: good examples lost",
              side)
        for entry in side["bad"]:
            check(entry["reported_correctly"], f"memory job {name}: {entry['name']} not as expected", entry)
        check(side["reported_but_not_injected"] == [], f"memory job {name}: failures not injected",
              side["reported_but_not_injected"])
        check(side["converged"] and side["verify_problems"] == 0, f"memory job {name}: re-run converged", side)
    check(result["memory"]["huge_texture"]["exit_code"] == 1, "huge texture: exit 1 (its failure)")
    check(result["memory"]["huge_hdri"]["exit_code"] == 0, "huge HDRI: exit 0 (used or refused, no scan failed)")
    check(all(row["good_examples_lost"] in (0, None) for row in result["kinds"]), "a kind lost good examples")
    assert not problems, "\n".join(problems)
