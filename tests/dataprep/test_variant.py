"""Variant choice: a libLLVM that Dr.Jit accepts is found by itself, and a bad one is refused loudly."""
import os
import subprocess
import sys

import pytest

from dataprep.variant import MIN_LLVM_MAJOR, find_libllvm, llvm_major


@pytest.mark.parametrize("name, major", [
    ("libLLVM-15.so.1", 15), ("libLLVM.so.19.1", 19), ("libLLVM-19.so", 19), ("libLLVM-14.0.6.so.1", 14),
    ("libLLVM.so", None),
])
def test_llvm_major_from_file_names(name, major):
    assert llvm_major(name) == major


def test_a_usable_libllvm_is_found_on_this_machine():
    path = find_libllvm()
    if path is None:
        pytest.skip("no libLLVM >= 16 installed (scripts/setup.sh installs libllvm19)")
    assert llvm_major(os.path.basename(path)) >= MIN_LLVM_MAJOR and os.path.isfile(path)


def _variant_in_subprocess(env_update):
    env = {k: v for k, v in os.environ.items() if k not in ("DRJIT_LIBLLVM_PATH", "DATAPREP_VARIANT")}
    env.update(env_update)
    code = "import dataprep.variant as v; mi = v.mitsuba(); print('VARIANT', mi.variant())"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout.split("VARIANT ")[-1].strip(), result.stderr


def test_default_choice_is_a_fast_variant():
    if find_libllvm() is None:
        pytest.skip("no libLLVM >= 16 installed")
    variant, _ = _variant_in_subprocess({})
    assert variant in ("llvm_ad_rgb", "cuda_ad_rgb")


def test_libllvm_15_is_refused_with_a_loud_warning_and_scalar_fallback():
    # Debian 12's libLLVM 15 crashes Dr.Jit 1.5; we must never hand it to Dr.Jit.
    variant, stderr = _variant_in_subprocess({"DRJIT_LIBLLVM_PATH": "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1"})
    if variant.startswith("cuda"):
        pytest.skip("a GPU is usable here, so the LLVM fallback is not exercised")
    assert variant == "scalar_rgb"
    assert "libllvm19" in stderr and "scalar_rgb" in stderr
