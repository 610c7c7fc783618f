#!/usr/bin/env bash
# Run an experiment as a Slurm job array: one shard per array task, then merge.
#
#   sbatch --array=0-7 experiments/slurm/evaluate_array.sh experiments/table1.toml
#   # after every task has finished:
#   triage merge --experiment experiments/table1.toml --from results/shard-*   --results experiments/results
#
# Every task needs the repository (with experiments/bundles/default calibrated once beforehand,
# e.g. `triage calibrate`, so that all shards share one bundle), a built `triage` and the worker's
# Python environment. Shards write to results/shard-<task>/ on a shared file system.
#SBATCH --job-name=triage-eval
#SBATCH --cpus-per-task=8
#SBATCH --time=02:00:00
#SBATCH --output=results/slurm-%A_%a.log
set -euo pipefail
experiment="${1:-experiments/table1.toml}"
shards="${SLURM_ARRAY_TASK_COUNT:?run this as a job array (sbatch --array=0-N)}"
task="${SLURM_ARRAY_TASK_ID:?run this as a job array}"
cd "${SLURM_SUBMIT_DIR:-.}"
mkdir -p results
./target/release/triage evaluate --experiment "$experiment" --shard "$task/$shards" \
  --results "results/shard-$task" --resume --threads "${SLURM_CPUS_PER_TASK:-0}"
