#!/usr/bin/env bash
# Set up everything this project needs on a fresh Debian 12 machine (root, Python 3.11):
# a libLLVM that Dr.Jit 1.5 accepts (Debian's default 15 crashes it), and a virtual
# environment in .venv with the project installed in editable mode.
set -euo pipefail
cd "$(dirname "$0")/.."

have_llvm() {
    local pattern
    for pattern in '/usr/lib/*/libLLVM.so.1[6-9]*' '/usr/lib/*/libLLVM-1[6-9].so*' '/usr/lib/*/libLLVM.so.[2-9][0-9]*' \
                   '/usr/lib/llvm-1[6-9]/lib/libLLVM*.so*' '/usr/lib/llvm-[2-9][0-9]/lib/libLLVM*.so*'; do
        compgen -G "$pattern" >/dev/null && return 0
    done
    return 1
}
if ! have_llvm; then
    if command -v apt-get >/dev/null; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -qq libllvm19 >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq libllvm19; }
    else
        echo "setup: no libLLVM >= 16 and no apt-get; install LLVM 16+ and set DRJIT_LIBLLVM_PATH" >&2
    fi
fi
# Debian's chromium for the browser test of `dataprep report` (tests/dataprep/checks/test_report.py drives it with
# Playwright; `playwright install` downloads browsers and is never run). Optional: without it that
# test skips.
if [ ! -x /usr/bin/chromium ]; then
    if command -v apt-get >/dev/null; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -qq chromium >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq chromium; } \
            || echo "setup: chromium not installed; tests/dataprep/checks/test_report.py's browser test will skip" >&2
    else
        echo "setup: no chromium and no apt-get; tests/dataprep/checks/test_report.py's browser test will skip" >&2
    fi
fi

PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
# pip's output without this machine's noise about missing local index folders; pip's own exit
# status still fails the script (pipefail), only grep's "nothing left to print" is ignored.
pip_install() { .venv/bin/python -m pip install -q --disable-pip-version-check "$@" 2>&1 | { grep -v "^WARNING: Location" || true; }; }
pip_install --upgrade pip
# torch first and pinned: 2.13.0 is a CPU build on local disk here; an unpinned resolve would
# download a multi-GB CUDA build. With it installed, the project's "torch>=2.3" adds nothing.
pip_install torch==2.13.0
pip_install -e '.[test]'
.venv/bin/python -c "import dataprep.variant as v; mi = v.mitsuba(); print('setup: mitsuba', mi.__version__, 'variant', mi.variant())"
