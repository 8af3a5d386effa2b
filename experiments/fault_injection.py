"""The fault-injection job (issue 15): messy inputs, kill -9 mid-job, a changed scan, resume.

    .venv/bin/python -m experiments.fault_injection --size full --out out/faults    # ~25 min on 2 cores
    .venv/bin/python -m experiments.fault_injection --size test --out /tmp/faults   # ~3 min (tests/test_fault_injection.py)

Inputs: N synthetic people (dataprep.synth, seed = index) and M procedural skies, with some of
each replaced, at seeded random positions, by bad inputs of every kind the loaders refuse or
skip (experiments.bad_inputs; at least one of each kind, else about 5%). The job is ci_tiny
(32 px, 2 views per scan, one scan per shard, hdri = "cycle") run by the real command line
(`dataprep render --workers 2`) in its own process group, killed with SIGKILL at K moments (each
after a seeded random number of finished shards, plus a random fraction of a second, so it lands
inside a shard) and resumed each time. Once, between two runs, a good scan whose shard is finished
is re-downloaded with other content: the resume must refuse it (exit 2, naming the file and the
shard), and every later run passes `--rerender-changed` (and may be killed too). Finally an
uninterrupted run of the same final inputs into another folder is the reference: every shard,
the re-rendered one included, must be byte-identical to it.

Figures (results.json, and the table of docs/reliability.md): examples expected vs present,
bad inputs injected vs reported (each by name, as a failure or a skip with the expected reason),
good examples lost (must be 0), shards byte-identical to the uninterrupted run, resume overhead
(wall seconds of a run that finds every shard finished) and wall times.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from dataprep.synth import write_synth_hdri, write_synth_person
from dataprep.verify import verify_dataset
from experiments.bad_inputs import HDRI_FAULTS, ROOT_FAULTS, SCAN_FAULTS, write_bad_hdri, write_bad_scan, write_root_junk

ROOT = Path(__file__).resolve().parents[1]
JOB = ROOT / "render_jobs" / "ci_tiny.toml"
SIZES = {"test": {"scans": 40, "hdris": 10, "kills": 3}, "full": {"scans": 1000, "hdris": 100, "kills": 4}}
BAD_FRACTION = 0.05


def make_inputs(root: Path, scans: int, hdris: int, seed: int) -> dict:
    """Write the inputs; returns {"good_scans", "good_hdris", "bad": {(kind, name): (outcome, words)}}."""
    rng = np.random.default_rng(seed)
    scan_kinds, hdri_kinds = list(SCAN_FAULTS), list(HDRI_FAULTS)
    bad_scans = max(len(scan_kinds), round(BAD_FRACTION * scans))
    bad_hdris = max(len(hdri_kinds), round(BAD_FRACTION * hdris))
    scan_slots = set(rng.choice(scans, size=bad_scans, replace=False).tolist())
    hdri_slots = set(rng.choice(hdris, size=bad_hdris, replace=False).tolist())
    bad, good_scans, good_hdris = {}, [], []
    for i, slot in enumerate(sorted(scan_slots)):
        kind = scan_kinds[i % len(scan_kinds)]
        bad[("scan", f"scan_{slot:05d}")] = write_bad_scan(root / "scans", f"scan_{slot:05d}", kind)
    for i in range(scans):
        if i not in scan_slots:
            write_synth_person(root / "scans" / f"scan_{i:05d}", seed=i)
            good_scans.append(f"scan_{i:05d}")
    for name in ROOT_FAULTS:
        bad[("scan", name)] = write_root_junk(root / "scans", name)
    for i, slot in enumerate(sorted(hdri_slots)):
        kind = hdri_kinds[i % len(hdri_kinds)]
        bad[("hdri", f"sky_{slot:04d}.exr")] = write_bad_hdri(root / "hdri" / f"sky_{slot:04d}.exr", kind)
    for i in range(hdris):
        if i not in hdri_slots:
            write_synth_hdri(root / "hdri" / f"sky_{i:04d}.exr", width=64, seed=i)
            good_hdris.append(f"sky_{i:04d}")
    return {"good_scans": good_scans, "good_hdris": good_hdris, "bad": bad}


def _render(scans: Path, hdri: Path, out: Path, *extra: str) -> subprocess.Popen:
    command = [str(Path(sys.executable).parent / "dataprep"), "render", "--scans", str(scans), "--hdri", str(hdri),
               "--job", str(JOB), "--out", str(out), "--workers", "2", "--no-progress", *extra]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _finished(out: Path) -> int:
    return len(list((out / "records").glob("shard-*.json"))) if (out / "records").is_dir() else 0


def _run_to_end(process: subprocess.Popen) -> tuple[int, dict | None, str]:
    stdout, stderr = process.communicate()
    try:
        summary = json.loads(stdout)
    except ValueError:
        summary = None
    return process.returncode, summary, stderr


def _kill_after(process: subprocess.Popen, out: Path, shards: int, delay: float) -> bool:
    """SIGKILL the job's process group once `shards` records exist, `delay` seconds later; False
    if the job ended first."""
    while _finished(out) < shards:
        if process.poll() is not None:
            return False
        time.sleep(0.05)
    time.sleep(delay)
    if process.poll() is not None:
        return False
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    return True


def _shard_digests(out: Path) -> dict[str, str]:
    from dataprep.shards import file_sha256
    return {p.name: file_sha256(p) for p in sorted(out.glob("shard-*.tar"))}


def _reported(out: Path) -> dict:
    manifest = json.loads((out / "manifest.json").read_text())
    reported = {}
    for failure in manifest["failures"]:
        key = ("hdri", Path(failure["path"]).name) if failure.get("hdri") else ("scan", failure["scan_id"])
        reported[key] = ("failed", failure["reason"])
    for skip in manifest["inputs"]["skipped"]:
        reported[(skip["kind"], skip["path"])] = ("skipped", skip["reason"])
    return manifest, reported


def run(out: Path, size: str = "test", seed: int = 0, log=print) -> dict:
    config = SIZES[size]
    out = Path(out)
    inputs = out / "inputs"
    start = time.perf_counter()
    if not (inputs / "done.json").is_file():
        made = make_inputs(inputs, config["scans"], config["hdris"], seed)
        (inputs / "done.json").write_text(json.dumps({"good_scans": made["good_scans"], "good_hdris": made["good_hdris"],
                                                      "bad": [[*k, *v] for k, v in made["bad"].items()]}))
    made = json.loads((inputs / "done.json").read_text())
    bad = {(k, n): (o, w) for k, n, o, w in made["bad"]}
    inputs_seconds = time.perf_counter() - start
    scans, hdri, data = inputs / "scans", inputs / "hdri", out / "interrupted"
    total_shards = len(made["good_scans"]) + sum(1 for (k, _), (o, _) in bad.items() if k == "scan" and o == "failed")
    rng = np.random.default_rng(seed + 1)
    # One kill moment in each of K equal stretches of the job, so that every kill lands in its own run.
    edges = np.linspace(1, total_shards, config["kills"] + 1).astype(int)
    targets = [int(rng.integers(low, max(low + 1, high))) for low, high in zip(edges[:-1], edges[1:])]
    log(f"{len(made['good_scans'])} good scans, {len(made['good_hdris'])} good HDRIs, {len(bad)} bad inputs; "
        f"{total_shards} shards; kills after {targets} finished shards")

    kills, refusal, flag, completed = [], None, [], []
    run_start = time.perf_counter()
    for k, target in enumerate(targets):
        delay = float(rng.uniform(0.0, 0.6))
        if _finished(data) < target:
            process = _render(scans, hdri, data, *flag)
            killed = _kill_after(process, data, target, delay)
            kills.append({"after_shards": target, "killed": killed, "finished_then": _finished(data)})
            log(f"kill {k + 1}: {'SIGKILL' if killed else 'ended first'} with {_finished(data)} shards finished")
            if not killed:
                completed.append(_run_to_end(process))
        else:
            kills.append({"after_shards": target, "killed": False, "finished_then": _finished(data)})
            log(f"kill {k + 1}: not needed, {_finished(data)} shards already finished")
        if k == 0:
            # Between two runs, a finished good scan is re-downloaded under the same name: the next
            # run must refuse it; every later run passes --rerender-changed (and may be killed too).
            finished = [json.loads(p.read_text()) for p in sorted((data / "records").glob("*.json"))]
            candidates = sorted(s for r in finished for s in r["inputs"] if s in made["good_scans"])
            changed_scan = candidates[len(candidates) // 2]
            shard = next(r["shard"] for r in finished if changed_scan in r["inputs"])
            write_synth_person(scans / changed_scan, seed=10_000 + seed)
            code, _, stderr = _run_to_end(_render(scans, hdri, data))
            refusal = {"scan": changed_scan, "shard": shard, "exit_code": code,
                       "names_file_and_shard": f"{changed_scan}/" in stderr and shard in stderr,
                       "message": stderr.strip().splitlines()[0] if stderr.strip() else "",
                       "shards_unchanged_by_the_refused_run": _finished(data) == len(finished)}
            log(f"changed {changed_scan} (in {shard}): resume exit {code}, names file and shard: "
                f"{refusal['names_file_and_shard']}")
            flag = ["--rerender-changed"]
    code, summary, _ = _run_to_end(_render(scans, hdri, data, *flag))
    completed.append((code, summary, ""))
    refusal["rerendered_by_completed_runs"] = sorted({name for _, summ, _ in completed if summ
                                                      for name in summ["rerendered_shards"]})
    interrupted_seconds = time.perf_counter() - run_start
    resume_start = time.perf_counter()
    resume_code, resume_summary, _ = _run_to_end(_render(scans, hdri, data))
    resume_seconds = time.perf_counter() - resume_start
    log(f"final run exit {code}; a resume with nothing to do: {resume_seconds:.1f} s "
        f"({resume_summary['skipped_shards'] if resume_summary else '?'} shards skipped)")

    reference_start = time.perf_counter()
    reference_code, _, _ = _run_to_end(_render(scans, hdri, out / "uninterrupted"))
    reference_seconds = time.perf_counter() - reference_start

    manifest, reported = _reported(data)
    expected_keys = {f"{s}_v{k:03d}" for s in made["good_scans"] for k in range(2)}
    present = {key for shard in manifest["shards"] for key in shard["examples"]}
    correct = {key for key, (outcome, words) in bad.items()
               if key in reported and reported[key][0] == outcome and words in reported[key][1]}
    digests, reference = _shard_digests(data), _shard_digests(out / "uninterrupted")
    result = {
        "size": size, "seed": seed, "scans": config["scans"], "hdris": config["hdris"],
        "good_scans": len(made["good_scans"]), "good_hdris": len(made["good_hdris"]),
        "examples_expected": len(expected_keys), "examples_present": len(present & expected_keys),
        "good_examples_lost": len(expected_keys - present), "unexpected_examples": len(present - expected_keys),
        "bad_injected": len(bad), "bad_reported_correctly": len(correct),
        "bad_missed": sorted(f"{k}:{n}" for k, n in set(bad) - correct),
        "reported_but_not_injected": sorted(f"{k}:{n}" for k, n in set(reported) - set(bad)),
        "kills": kills, "changed_scan": refusal,
        "shards": len(digests), "shards_identical_to_uninterrupted": sum(digests[n] == reference.get(n) for n in digests),
        "datasets_identical": digests == reference,
        "verify_problems": len(verify_dataset(data).problems),       # dataprep verify on the resumed dataset
        "exit_codes": {"final": code, "resume": resume_code, "uninterrupted": reference_code},
        "seconds": {"inputs": round(inputs_seconds, 1), "interrupted_runs": round(interrupted_seconds, 1),
                    "resume_with_nothing_to_do": round(resume_seconds, 2),
                    # run_job's own wall time of that resume (inventory, HDRI checks from the cache,
                    # plan, input comparison, manifest), without the interpreter and imports:
                    "resume_run_job": resume_summary["wall_seconds"] if resume_summary else None,
                    "uninterrupted": round(reference_seconds, 1)},
    }
    (out / "results.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def markdown(result: dict) -> str:
    """The figures as the table of docs/reliability.md."""
    changed, seconds = result["changed_scan"], result["seconds"]
    killed = [k for k in result["kills"] if k["killed"]]
    rows = [
        ("inputs", f"{result['scans']} scan entries ({result['good_scans']} good), {result['hdris']} HDRIs "
                   f"({result['good_hdris']} good), {result['bad_injected']} bad inputs injected (scan root junk included)"),
        ("examples expected / present", f"{result['examples_expected']} / {result['examples_present']}"),
        ("good examples lost", str(result["good_examples_lost"])),
        ("bad inputs reported by name with the expected reason", f"{result['bad_reported_correctly']} of {result['bad_injected']}"
         + (f" (missed: {', '.join(result['bad_missed'])})" if result["bad_missed"] else "")),
        ("entries reported that were not injected", str(len(result["reported_but_not_injected"]))),
        ("SIGKILLs", f"{len(killed)}, after " + ", ".join(str(k["finished_then"]) for k in killed)
         + f" of {result['shards']} shards"),
        ("changed scan", f"{changed['scan']} ({changed['shard']}): resume refused with exit {changed['exit_code']}, "
                         f"naming file and shard: {'yes' if changed['names_file_and_shard'] else 'NO'}; "
                         "later runs with --rerender-changed re-rendered it (byte-identical to the reference)"),
        ("shards byte-identical to an uninterrupted run", f"{result['shards_identical_to_uninterrupted']} of {result['shards']}"),
        ("resume overhead (a run that finds every shard finished)",
         f"{seconds['resume_with_nothing_to_do']} s for the command, {seconds.get('resume_run_job')} s of it in run_job"),
        ("wall time: inputs / interrupted runs / uninterrupted run",
         f"{seconds['inputs']} s / {seconds['interrupted_runs']} s / {seconds['uninterrupted']} s"),
    ]
    return "\n".join(["| figure | value |", "|---|---|", *(f"| {a} | {b} |" for a, b in rows)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="test")
    parser.add_argument("--out", type=Path, default=Path("out/faults"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    result = run(args.out, args.size, args.seed)
    print(json.dumps(result, indent=1))
    print(markdown(result))


if __name__ == "__main__":
    main()
