"""Peak memory of decoding a huge texture and a huge HDRI, stage by stage (issue 23, item 3).

    .venv/bin/python benchmarks/decode_memory.py                     # this tree (~3 min on 2 cores)
    .venv/bin/python benchmarks/decode_memory.py --before bd7a153    # and the same stages on an older commit
    .venv/bin/python benchmarks/decode_memory.py --json out/bench/decode_memory.json

Makes its inputs in a temporary folder (or --work): the procedural person of dataprep.synth.procedural
with its atlas scaled to a genuine 8192x8192 RGB PNG (nearest-neighbour, so its UVs still hit
their cells, plus per-row noise), a 16384x8192 float32 RGB EXR (ZIP) written with OpenEXR, and
the 64-px one-view job below. Every stage runs in a fresh Python process whose peak resident
set size (``ru_maxrss`` of ``os.wait4``: the largest process of its tree, workers included) is
reported, next to a bare ``import`` of the same modules for reference. A render stage also
samples the summed RSS of the whole process tree (/proc, every 0.1 s): with two workers that is
what the machine must hold.

``--before REV`` exports ``dataprep/`` of commit REV with ``git archive`` into the work folder
and runs every stage there as well (stages that REV lacks are reported as such), so one run
prints the before and after columns side by side.

Targets (issue 23): the 8192^2 texture scan renders (one example, 64 px, ``dataprep render
--workers 1``) with a job peak <= 1.5 GB; a 16384x8192 HDRI is checked and renders with two
workers on a 24 GB machine; decoding costs at most ~2x the decoded float32 size.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXTURE = 8192
HDRI_W, HDRI_H = 16384, 8192
GB = 1e9

JOB = """seed = 1
[image]
resolution = 64
[camera]
views_per_scan = 1
[render]
spp = 4
[points]
surface = 256
near_per_sigma = 128
uniform = 64
[output]
examples_per_shard = 1
"""

MAKE_INPUTS = """
import sys
import numpy as np, OpenEXR
from pathlib import Path
from PIL import Image
from dataprep.synth.procedural import write_synth_person
root = Path(sys.argv[1])
for name in ("small_a", "small_b"):
    write_synth_person(root / "scans_small" / name, seed=len(name))
folder = root / "scans_8k" / "big"
write_synth_person(folder)
atlas = np.asarray(Image.open(folder / "albedo.png").convert("RGB"))
scale = {texture} // atlas.shape[0]
big = np.repeat(np.repeat(atlas, scale, axis=0), scale, axis=1)
big += np.random.default_rng(0).integers(0, 8, size=(big.shape[0], 1, 1), dtype=np.uint8)
Image.fromarray(big).save(folder / "albedo.png", compress_level=1)
del big
rows = np.linspace(2.0, 0.1, {h}, dtype=np.float32)[:, None]
rgb = np.empty(({h}, {w}, 3), np.float32)
for c in range(3):
    rgb[..., c] = rows * np.float32(0.8 + 0.1 * c)
rgb[: {h} // 64, : {w} // 64] = 50.0          # a bright patch: the map is not constant
(root / "hdri_16k").mkdir(parents=True, exist_ok=True)
with OpenEXR.File({{"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}}, {{"RGB": rgb}}) as f:
    f.write(str(root / "hdri_16k" / "huge.exr"))
""".format(texture=TEXTURE, h=HDRI_H, w=HDRI_W)

# name -> (what it measures, code run with argv[1] = the work folder). Each ends by printing
# one JSON line (extra facts); a stage the tree cannot run prints {"missing": reason}.
STAGES = {
    "import": ("import dataprep.inputs.scans, dataprep.inputs.hdri, dataprep.inputs.inventory (reference)", """
import dataprep.inputs.scans, dataprep.inputs.hdri, dataprep.inputs.inventory
print(json.dumps({}))
"""),
    "read_texture": ("scans.read_texture of the 8192^2 PNG", """
from dataprep.inputs.scans import read_texture
texture, _ = read_texture(work / "scans_8k" / "big" / "albedo.png")
print(json.dumps({"shape": list(texture.shape), "dtype": str(texture.dtype), "decoded_bytes": texture.nbytes}))
"""),
    "load_scan": ("scans.load_scan of the 8192^2-texture scan", """
from dataprep.inputs.scans import discover_scans, load_scan
scan = load_scan(discover_scans(work / "scans_8k")[0])
print(json.dumps({"decoded_bytes": scan.texture.nbytes}))
"""),
    "render_8k_texture": ("dataprep render --workers 1 of the 8192^2-texture scan (job peak)", """
code = cli(["render", "--scans", str(work / "scans_8k"), "--job", str(work / "job64.toml"),
            "--out", str(fresh(work / "out_8k")), "--workers", "1", "--no-progress"])
print(json.dumps({"exit": code, **manifest(work / "out_8k")}))
"""),
    "load_environment": ("hdri.load_environment of the 16384x8192 EXR", """
from dataprep.inputs.hdri import load_environment
env = load_environment(work / "hdri_16k" / "huge.exr")
print(json.dumps({"decoded_bytes": env.radiance.nbytes, "mean_luminance": env.mean_luminance}))
"""),
    "check_environment": ("hdri.check_environment of the 16384x8192 EXR (validation only)", """
import dataprep.inputs.hdri as hdri
if not hasattr(hdri, "check_environment"):
    print(json.dumps({"missing": "no hdri.check_environment"}))
else:
    print(json.dumps({"mean_luminance": hdri.check_environment(work / "hdri_16k" / "huge.exr")}))
"""),
    "check_hdris": ("inputs.check_hdris of the 16384x8192 EXR (what the main process runs)", """
from dataprep.inputs.inventory import check_hdris
check, = check_hdris([work / "hdri_16k" / "huge.exr"])
print(json.dumps({"problem": check.problem}))
"""),
    "render_16k_hdri": ("dataprep render --workers 2 of two scans under the 16384x8192 HDRI (job peak)", """
code = cli(["render", "--scans", str(work / "scans_small"), "--hdri", str(work / "hdri_16k"),
            "--job", str(work / "job64.toml"), "--out", str(fresh(work / "out_16k")), "--workers", "2",
            "--no-progress"])
print(json.dumps({"exit": code, **manifest(work / "out_16k")}))
"""),
    "render_16k_hdri_1w": ("dataprep render --workers 1 of two scans under the 16384x8192 HDRI (job peak)", """
code = cli(["render", "--scans", str(work / "scans_small"), "--hdri", str(work / "hdri_16k"),
            "--job", str(work / "job64.toml"), "--out", str(fresh(work / "out_16k_1w")), "--workers", "1",
            "--no-progress"])
print(json.dumps({"exit": code, **manifest(work / "out_16k_1w")}))
"""),
}

PRELUDE = """
import json, shutil, sys
from pathlib import Path
work = Path(sys.argv[1])

def fresh(path):
    shutil.rmtree(path, ignore_errors=True)
    return path

def cli(argv):
    import contextlib, io
    from dataprep.cli import main
    with contextlib.redirect_stdout(io.StringIO()):
        return main(argv)

def manifest(out):
    path = out / "manifest.json"
    if not path.is_file():
        return {"manifest": False}
    data = json.loads(path.read_text())
    examples = sum(len(shard.get("examples", [])) for shard in data.get("shards", []))
    return {"manifest": True, "examples": data.get("num_examples", examples),
            "failures": [f.get("reason") for f in data.get("failures", [])]}
"""


def _tree_rss(pid: int) -> int:
    """Summed VmRSS (bytes) of `pid` and every descendant, from /proc."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/status") as status:
                fields = dict(line.split(":", 1) for line in status if ":" in line)
        except OSError:
            continue
        children.setdefault(int(fields["PPid"]), []).append(int(entry))
        rss[int(entry)] = int(fields.get("VmRSS", "0 kB").split()[0]) * 1024
    total, stack = 0, [pid]
    while stack:
        p = stack.pop()
        total += rss.get(p, 0)
        stack += children.get(p, [])
    return total


def run_stage(tree: Path, work: Path, code: str) -> dict:
    """Run `code` in a fresh interpreter on `tree`: its peak RSS (``ru_maxrss`` from ``os.wait4``:
    the largest process of its tree), the peak of the tree's summed RSS, seconds, and the JSON it
    printed last."""
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-c", PRELUDE + textwrap.dedent(code), str(work)],
                                cwd=tree, env=env, stdout=out, stderr=err)
        tree_peak, done = [0], threading.Event()

        def sample():
            while not done.is_set():
                tree_peak[0] = max(tree_peak[0], _tree_rss(proc.pid))
                done.wait(0.1)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        done.set()
        sampler.join()
        seconds = time.perf_counter() - start
        out.seek(0)
        err.seek(0)
        lines = [line for line in out.read().splitlines() if line.startswith("{")]
        stderr = err.read().strip().splitlines()
    facts = json.loads(lines[-1]) if lines else {}
    return {"rc": proc.returncode, "seconds": round(seconds, 1), "peak_bytes": usage.ru_maxrss * 1024,
            "tree_peak_bytes": tree_peak[0], "facts": facts,
            "stderr_tail": stderr[-3:] if proc.returncode else []}


def export_tree(rev: str, work: Path) -> Path:
    """dataprep/ of commit `rev` (git archive: the repository is only read)."""
    tree = work / f"tree_{rev}"
    if not (tree / "dataprep").is_dir():
        tree.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "dataprep"], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return tree


def make_inputs(work: Path) -> None:
    if not (work / "hdri_16k" / "huge.exr").is_file():
        subprocess.run([sys.executable, "-c", MAKE_INPUTS, str(work)], cwd=ROOT, check=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    (work / "job64.toml").write_text(JOB)


def _cell(result: dict | None) -> str:
    if result is None:
        return "-"
    if result["facts"].get("missing"):
        return "(absent)"
    if result["rc"] != 0:
        return f"rc {result['rc']}"
    return f"{result['peak_bytes'] / GB:.2f} GB"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, help="folder for the inputs (kept); default: a temporary one")
    parser.add_argument("--before", metavar="REV", help="also run every stage on dataprep/ of this commit")
    parser.add_argument("--no-after", action="store_true", help="with --before: measure only that commit")
    parser.add_argument("--stages", nargs="+", choices=list(STAGES), default=list(STAGES))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    temporary = None if args.work else tempfile.TemporaryDirectory(prefix="decode_memory_")
    work = Path(args.work or temporary.name)
    work.mkdir(parents=True, exist_ok=True)
    make_inputs(work)
    trees = {} if args.before and args.no_after else {"after": ROOT}
    if args.before:
        try:
            trees = {"before": export_tree(args.before, work), **trees}
        except subprocess.CalledProcessError as error:   # a shallow clone lacks the commit
            print(f"decode_memory: no 'before' column: git archive {args.before} failed "
                  f"({error.stderr.decode(errors='replace').strip()})", file=sys.stderr)
            if not trees:
                raise SystemExit(2) from None
    results: dict[str, dict[str, dict]] = {name: {} for name in trees}
    for stage in args.stages:
        for name, tree in trees.items():
            results[name][stage] = result = run_stage(tree, work, STAGES[stage][1])
            print(f"{stage:18s} {name:6s} peak {_cell(result):>10s}  tree {result['tree_peak_bytes'] / GB:5.2f} GB"
                  f"  {result['seconds']:6.1f} s  {json.dumps(result['facts'])[:110]}"
                  + (f"  stderr: {result['stderr_tail']}" if result["stderr_tail"] else ""), flush=True)
    print()
    print(f"{'stage':18s} " + " ".join(f"{name:>10s}" for name in trees) + "   what")
    for stage in args.stages:
        print(f"{stage:18s} " + " ".join(f"{_cell(results[n].get(stage)):>10s}" for n in trees)
              + f"   {STAGES[stage][0]}")
    after = results.get("after", results.get("before"))
    texture = after.get("render_8k_texture")
    if texture is not None:
        ok = texture["rc"] == 0 and texture["facts"].get("manifest") and not texture["facts"].get("failures")
        print(f"target: 8192^2 texture scan renders with job peak <= 1.5 GB: measured "
              f"{texture['peak_bytes'] / GB:.2f} GB, {'rendered' if ok else 'NOT rendered'} -> "
              f"{'met' if ok and texture['peak_bytes'] <= 1.5 * GB else 'missed'}")
    checked = after.get("check_hdris")
    for stage, workers in (("render_16k_hdri", 2), ("render_16k_hdri_1w", 1)):
        hdri = after.get(stage)
        if hdri is None or checked is None:
            continue
        ok = (hdri["rc"] == 0 and hdri["facts"].get("manifest") and not hdri["facts"].get("failures")
              and checked["rc"] == 0 and checked["facts"].get("problem") is None)
        print(f"target: 16384x8192 HDRI checked (peak {checked['peak_bytes'] / GB:.2f} GB) and rendered with "
              f"{workers} workers "
              f"(largest process {hdri['peak_bytes'] / GB:.2f} GB, whole tree {hdri['tree_peak_bytes'] / GB:.2f} GB) "
              f"-> {'met' if ok else 'missed'}")
    for stage, decoded in (("read_texture", "decoded_bytes"), ("load_environment", "decoded_bytes")):
        result, base = after.get(stage), after.get("import")
        if result and base and result["rc"] == 0 and result["facts"].get(decoded):
            ratio = (result["peak_bytes"] - base["peak_bytes"]) / result["facts"][decoded]
            print(f"target: {stage} costs <= ~2x its decoded size: measured {ratio:.2f}x "
                  f"(peak above the bare import / decoded bytes) -> {'met' if ratio <= 2.05 else 'missed'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    if temporary is not None:
        temporary.cleanup()


if __name__ == "__main__":
    main()
