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
from dataprep.cameras import orbit_pose, perspective
from dataprep.example import Lighting, render_example
from dataprep.hdri import Environment
from dataprep.scene import build_scene
from dataprep.variant import mitsuba
mi = mitsuba()
import drjit as dr
scan = coloured_scan(sphere(0.5, subdivisions=3), 0.5)
sky = np.ones((16, 32, 3), np.float32)
sky[:8] = 3.0
environment = Environment("sky", None, sky, 2.0)
camera = lambda k: perspective(32, 32, 30.0 + k, orbit_pose(40.0 * k, 5.0 * k, 3.0 + 0.1 * k))
rs = build_scene(scan, camera(0), environment)
compiled = []
dr.set_flag(dr.JitFlag.KernelHistory, True)
for k in range(5):
    dr.eval()
    dr.kernel_history()  # drains the history, including anything launched before this view
    render_example(rs, scan, environment, camera(k), Lighting(rotation_deg=25.0 * k, ev=0.5 * k),
                   spp=4, seed=k, example_id=f"k{k}")
    dr.eval()
    kernels = [e for e in dr.kernel_history() if e["type"] == dr.KernelType.JIT]
    compiled.append(sum(1 for e in kernels if not e["cache_hit"]))
print(json.dumps({"variant": mi.variant(), "compiled": compiled}))
'''


def test_new_camera_lighting_and_seed_compile_no_new_kernel(tmp_path):
    from pathlib import Path
    result = subprocess.run([sys.executable, "-c", CHECK, str(Path(__file__).parent)], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["variant"].startswith(("llvm", "cuda"))
    assert report["compiled"][2:] == [0, 0, 0], report  # views 0 and 1 may compile; later views must not
