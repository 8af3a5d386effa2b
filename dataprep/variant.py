"""Choose the Mitsuba variant once per process: CUDA if usable, else LLVM with a libLLVM that
Dr.Jit accepts, else scalar with a loud warning.

Why this module exists: Dr.Jit 1.5 crashes with Debian 12's default libLLVM 15 ("LLVM ERROR:
Cannot select ... fminimum") and works with libLLVM 19. Dr.Jit reads ``DRJIT_LIBLLVM_PATH``
when it is first imported, so the path must be set before anything imports drjit or mitsuba;
every module that needs Mitsuba calls :func:`mitsuba` instead of importing it at the top.
"""
from __future__ import annotations

import glob
import os
import re
import sys
import warnings

MIN_LLVM_MAJOR = 16  # measured: 15 crashes Dr.Jit 1.5 on this Debian; 19 works
LLVM_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
)
_PREFERENCE = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")


class VariantError(RuntimeError):
    """The requested Mitsuba variant cannot run on this machine."""
_chosen: str | None = None


def llvm_major(path: str) -> int | None:
    """The LLVM major version in a library file name (libLLVM-19.so, libLLVM.so.19.1, ...)."""
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    return int(m.group(1)) if m else None


def find_libllvm() -> str | None:
    """The newest libLLVM >= MIN_LLVM_MAJOR on this machine, or None."""
    found = {}
    for pattern in LLVM_SEARCH_GLOBS:
        for path in glob.glob(pattern):
            major = llvm_major(path)
            if major is not None and major >= MIN_LLVM_MAJOR and os.path.isfile(path):
                found.setdefault(major, path)
    return found[max(found)] if found else None


def _try(mi, name: str) -> bool:
    try:
        mi.set_variant(name)
        if name.startswith("cuda"):
            import drjit as dr
            dr.eval(dr.cuda.Float(1.0))  # set_variant can succeed without a usable device
        return True
    except Exception:  # noqa: BLE001 - any failure means "not usable here"; we try the next one
        return False


def mitsuba(variant: str | None = None):
    """Import Mitsuba with the best usable variant (or ``variant`` / $DATAPREP_VARIANT) and return it."""
    global _chosen
    requested = variant or os.environ.get("DATAPREP_VARIANT")
    if _chosen is not None and (requested is None or requested == _chosen):
        import mitsuba as mi
        return mi
    if "drjit" not in sys.modules and not os.environ.get("DRJIT_LIBLLVM_PATH"):
        lib = find_libllvm()
        if lib:
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
    import mitsuba as mi

    candidates = (requested,) if requested else _PREFERENCE
    for name in candidates:
        if name.startswith("llvm") and not _llvm_usable():
            continue
        if _try(mi, name):
            _chosen = name
            if name.startswith("scalar"):
                warnings.warn(
                    "dataprep: no usable libLLVM >= %d found (install it with `apt-get install -y "
                    "libllvm19` or set DRJIT_LIBLLVM_PATH); falling back to Mitsuba's scalar_rgb "
                    "variant, which is 10-100x slower." % MIN_LLVM_MAJOR,
                    RuntimeWarning, stacklevel=2)
            return mi
    raise VariantError(f"Mitsuba variant {requested or _PREFERENCE} is not usable on this machine "
                       f"(DRJIT_LIBLLVM_PATH={os.environ.get('DRJIT_LIBLLVM_PATH')!r})")


def _llvm_usable() -> bool:
    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if path:
        major = llvm_major(os.path.realpath(path)) or llvm_major(path)
        return major is None or major >= MIN_LLVM_MAJOR
    return False


def current() -> str | None:
    """The variant chosen in this process, or None before :func:`mitsuba` was called."""
    return _chosen


def render_threads() -> int:
    """The CPU threads the renderer was given (executors set it per worker process)."""
    mitsuba()
    import drjit as dr
    return max(1, dr.thread_count())
