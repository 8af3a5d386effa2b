"""Many views of one scene reuse compiled kernels: per-view values reach Mitsuba as opaque
variables through mi.traverse, not as literals baked into new kernels.

Run in a fresh process, as a render worker is: Dr.Jit's kernel history is process-global, and
kernels launched lazily by earlier tests in the same process would be counted against a view."""
import json
import subprocess
import sys

CHECK = r'''
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from conftest import coloured_scan, sphere
from dataprep.render.cameras import orbit_pose, perspective
from dataprep.render.example import Lighting, render_example
from dataprep.inputs.hdri import Environment
from dataprep.render.scene import build_scene
from dataprep.variant import mitsuba
mi = mitsuba()
import drjit as dr
scan = coloured_scan(sphere(0.5, subdivisions=3), 0.5)
sky = np.ones((16, 32, 3), np.float32)
sky[:8] = 3.0
environment = Environment("sky", None, sky, 2.0)
# Fresh values every run, so that kernels with baked-in literals cannot come from Dr.Jit's disk cache.
offset = float(np.random.default_rng().uniform(0.0, 1.0))
camera = lambda k: perspective(32, 32, 30.0 + k + offset, orbit_pose(40.0 * k + offset, 5.0 * k, 3.0 + 0.1 * k))
rs = build_scene(scan, camera(0), environment)
compiled = []
dr.set_flag(dr.JitFlag.KernelHistory, True)
for k in range(5):
    dr.eval()
    dr.kernel_history()  # drains the history, including anything launched before this view
    render_example(rs, scan, environment, camera(k), Lighting(rotation_deg=25.0 * k + offset, ev=0.5 * k + offset),
                   spp=4, seed=k, example_id=f"k{k}")
    dr.eval()
    kernels = [e for e in dr.kernel_history() if e["type"] == dr.KernelType.JIT]
    compiled.append([e["backend_time"] + e["codegen_time"] for e in kernels if not e["cache_hit"]])  # ms
print(json.dumps({"variant": mi.variant(), "compiled": compiled}))
'''


def test_new_camera_lighting_and_seed_compile_no_new_kernel(tmp_path):
    from pathlib import Path
    result = subprocess.run([sys.executable, "-c", CHECK, str(Path(__file__).resolve().parents[2])], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["variant"].startswith(("llvm", "cuda"))
    later = report["compiled"][2:]  # views 0 and 1 may compile; later views must reuse the kernels
    # Before per-view values were made opaque, every view compiled 2 kernels (~60 ms + ~300 ms of
    # LLVM time). Measured since: 11 of 12 fresh runs compile nothing after view 1, one compiled a
    # single ~50 ms kernel at one view (cause not identified), so allow one small compile in total.
    assert sum(len(view) for view in later) <= 1, report
    assert sum(sum(view) for view in later) < 150.0, report
