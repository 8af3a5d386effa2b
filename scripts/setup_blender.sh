#!/usr/bin/env bash
# Blender (bpy, the Cycles renderer BlenderProc uses) for benchmarks/peers.py, in its own venv.
#
# Why a separate venv (.venv-blender): bpy pins its own numpy and ships its own copies of
# libraries (OpenImageIO, OpenEXR, ...) that would fight the project's in .venv.
# Why bpy 5.0.1: it is the version an earlier prototype timed (Cycles CPU 5.3-6.2 s at 64 spp,
# 512x512), and PyPI has a wheel of it for Python 3.11, the Python Blender 5.0 is built against
# (each bpy release supports exactly one Python minor version). Override with BPY_VERSION=...
# Idempotent: an existing venv with the right bpy is left alone.
set -euo pipefail
cd "$(dirname "$0")/.."

BPY_VERSION=${BPY_VERSION:-5.0.1}
PYTHON=${PYTHON:-python3}
VENV=.venv-blender

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
installed=$("$VENV/bin/python" -c "import importlib.metadata as m; print(m.version('bpy'))" 2>/dev/null || true)
if [ "$installed" != "$BPY_VERSION" ]; then
    # pip's noise about this machine's missing local index folders is dropped; pip's own exit
    # status still fails the script (pipefail), only grep's "nothing left to print" is ignored.
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check "bpy==$BPY_VERSION" 2>&1 \
        | { grep -v "^WARNING: Location" || true; }
fi
# Importing bpy is the real test: it loads the wheel's shared libraries (Blender itself) on this machine.
"$VENV/bin/python" -c "import bpy; print('setup_blender: Blender', bpy.app.version_string, 'at $VENV')"
