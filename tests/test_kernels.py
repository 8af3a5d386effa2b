"""Many views of one scene reuse compiled kernels: per-view values reach Mitsuba as opaque
variables through mi.traverse, not as literals baked into new kernels."""
import numpy as np

from conftest import coloured_scan, sphere
from dataprep.cameras import orbit_pose, perspective
from dataprep.example import Lighting, render_example
from dataprep.hdri import Environment
from dataprep.scene import build_scene
from dataprep.variant import mitsuba


def test_new_camera_lighting_and_seed_compile_no_new_kernel(tmp_path):
    mi = mitsuba()
    import drjit as dr

    scan = coloured_scan(sphere(0.5, subdivisions=3), 0.5)
    sky = np.ones((16, 32, 3), np.float32)
    sky[:8] = 3.0
    environment = Environment("sky", tmp_path / "sky.exr", sky, 2.0)
    camera = lambda k: perspective(32, 32, 30.0 + k, orbit_pose(40.0 * k, 5.0 * k, 3.0 + 0.1 * k))  # noqa: E731
    rs = build_scene(scan, camera(0), environment)
    compiled = []
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for k in range(4):
            dr.kernel_history()  # drains the history
            render_example(rs, scan, environment, camera(k), Lighting(rotation_deg=25.0 * k, ev=0.5 * k),
                           spp=4, seed=k, example_id=f"k{k}")
            kernels = [e for e in dr.kernel_history() if e["type"] == dr.KernelType.JIT]
            compiled.append(sum(1 for e in kernels if not e["cache_hit"]))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert mi.variant().startswith(("llvm", "cuda"))
    assert compiled[2:] == [0, 0], compiled  # view 0 (and 1) may compile; later views must not
