#!/bin/bash
# Runs a sweep as a Slurm job array: each task runs one shard into the shared folder.
#   sbatch --array=0-9 scripts/sweep.sbatch scenarios/sweeps/small_debris.toml /scratch/$USER/rats-sweep
# then, once every task has finished:
#   rats sweep summarize /scratch/$USER/rats-sweep
# A task that is killed and resubmitted skips the runs it already finished.
#SBATCH --job-name=rats-sweep
#SBATCH --cpus-per-task=2
#SBATCH --time=02:00:00
#SBATCH --output=rats-sweep-%A_%a.log
set -euo pipefail
sweep=${1:?usage: sbatch --array=0-(N-1) scripts/sweep.sbatch SWEEP.toml OUT_DIR}
out=${2:?usage: sbatch --array=0-(N-1) scripts/sweep.sbatch SWEEP.toml OUT_DIR}
rats=${RATS:-rats}
"$rats" sweep "$sweep" --out "$out" \
  --shard "${SLURM_ARRAY_TASK_ID}/${SLURM_ARRAY_TASK_COUNT}" \
  --jobs "${SLURM_CPUS_PER_TASK:-1}"
