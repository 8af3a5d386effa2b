#!/usr/bin/env bash
# Set up, then run every test (fast and end-to-end). pytest's exit code 5 ("no tests collected")
# is turned into a failure: an empty run is not a pass.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh || exit 1
.venv/bin/python scripts/check_imports.py    # circles and imports against the floors: 0 and 0
imports=$?
.venv/bin/python -m pytest -q -rs "$@"
status=$?
if [ "$imports" -ne 0 ] && [ "$status" -eq 0 ]; then
    status=1
fi
if [ "$status" -eq 5 ]; then
    echo "test.sh: pytest collected no tests; failing" >&2
    exit 1
fi
exit "$status"
