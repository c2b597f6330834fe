#!/usr/bin/env bash
# Reprocess many session (or stack) folders, one array task each: task K reconstructs the
# K-th folder listed in LIST (one path per line, on a filesystem every node sees) with
# `reflectd reconstruct`, writing each folder's results/ as a single run does.
#
#   sbatch --array=1-$(wc -l < LIST) reprocess-sessions.sbatch LIST [RECIPE OPTIONS...]
#
# Add %M to --array (e.g. --array=1-500%20) to run at most M at once.
#SBATCH --job-name=reflectd-reprocess
#SBATCH --cpus-per-task=1
#SBATCH --output=reflectd-reprocess-%A_%a.out
set -euo pipefail
list=${1:?usage: sbatch --array=1-K reprocess-sessions.sbatch LIST [RECIPE OPTIONS...]}
shift
dir=$(sed -n "${SLURM_ARRAY_TASK_ID}p" "$list")
if [ -z "$dir" ]; then
    echo "line $SLURM_ARRAY_TASK_ID of $list is empty or missing" >&2
    exit 2
fi
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
exec "${REFLECTD:-reflectd}" reconstruct "$dir" "$@"
