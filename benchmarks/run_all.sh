#!/usr/bin/env bash
# Every benchmark of docs/performance.md, one after the other, on an otherwise idle machine:
#     bash benchmarks/run_all.sh [OUT]          (default OUT = out/bench; ~55 min on 2 cores)
# Each script prints its tables and "measured vs target" lines (also saved to OUT/<name>.txt) and
# writes its numbers to OUT/<name>.json. Sets up the project first (scripts/setup.sh) and, for
# the peer comparison, embreex and Blender (scripts/setup_blender.sh, ~1 GB, its own venv).
# SKIP_BLENDER=1 leaves Blender out (peers.py then compares with trimesh + embreex only).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-out/bench}
mkdir -p "$OUT"
bash scripts/setup.sh
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[bench]' 2>&1 | { grep -v "^WARNING: Location" || true; }
[ "${SKIP_BLENDER:-0}" = 1 ] || bash scripts/setup_blender.sh

failed=""
run() {  # run NAME ARGS...: benchmarks/NAME.py ARGS --json OUT/NAME.json, output teed to OUT/NAME.txt
    local name=$1; shift
    echo "== benchmarks/$name.py $*"
    .venv/bin/python "benchmarks/$name.py" "$@" --json "$OUT/$name.json" 2>&1 | tee "$OUT/$name.txt" \
        || failed="$failed $name"  # the others still run; the script fails at the end
}
run render_stages
run render_scaling
run render_memory
run decode_memory --before bd7a153
run peers
run loader
run training --keep "$OUT/train"
run denormals
run watertight
run points_diet
run denoise --cache "$OUT/denoise_cache" --figure docs/images/denoise_error_vs_time.png
run render_throughput --job render_jobs/paper_512.toml --scans 2 --views 4 --workers 1 --compare-raw
run sampling_strategies --checkpoint "$OUT/train/run_2threads/checkpoint.pt" --shards "$OUT/train/dataset" \
    --key synth_person_v000 --steps 100
echo "== targets"
grep -h -i "target" "$OUT"/*.txt || true
if [ -n "$failed" ]; then
    echo "run_all: failed:$failed" >&2
    exit 1
fi
