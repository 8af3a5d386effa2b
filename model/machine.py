"""What a run's floats depend on besides its seed: the CPU, the kernel path torch picks for it, the
threads, the math libraries and the environment variables that steer them (docs/ambiguity.md,
"What differs between machines"). experiments/ambiguity.py records it in every results.json.
"""
from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np
import torch

# Variables that change which kernels or how many threads the math libraries use.
STEERING_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OPENBLAS_CORETYPE",
                      "OPENBLAS_L2_SIZE", "ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS",
                      "DNNL_MAX_CPU_ISA", "ONEDNN_MAX_CPU_ISA", "CUBLAS_WORKSPACE_CONFIG")


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The processor's model name, as `lscpu` prints it ("Model name"), or platform's guess."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def describe() -> dict:
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),   # the SIMD path of ATen's kernels
        "torch_threads": torch.get_num_threads(),
        "mkl": torch.backends.mkl.is_available(),
        "mkldnn": torch.backends.mkldnn.is_available(),
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "environment": {name: os.environ[name] for name in STEERING_VARIABLES if name in os.environ},
    }
