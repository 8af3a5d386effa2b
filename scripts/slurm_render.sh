#!/usr/bin/env bash
# Render one slice of a dataset per Slurm array task, then join the slices:
#
#   sbatch --array=0-99 scripts/slurm_render.sh /shared/scans /shared/hdri /shared/datasets/paper512
#   # when every task has finished:
#   .venv/bin/dataprep merge-manifests /shared/datasets/paper512
#
# Every task plans the whole job (cheap: no file is rendered or hashed) and renders the shards
# i with i mod N == SLURM_ARRAY_TASK_ID. A task that dies can simply be resubmitted: finished
# shards are skipped, unfinished ones redone. The output folder must be on a shared filesystem.
#SBATCH --job-name=dataprep-render
#SBATCH --cpus-per-task=16
#SBATCH --mem=32G
#SBATCH --time=12:00:00
#SBATCH --output=logs/render-%A_%a.out
set -euo pipefail
scans=$1 hdri=$2 out=$3
job=${JOB:-render_jobs/paper_512.toml}
cd "${SLURM_SUBMIT_DIR:-.}"
exec .venv/bin/dataprep render --scans "$scans" --hdri "$hdri" --job "$job" --out "$out" \
    --task-index "$SLURM_ARRAY_TASK_ID" --num-tasks "${SLURM_ARRAY_TASK_COUNT:?run as an array job}" \
    --workers 1 --no-progress
