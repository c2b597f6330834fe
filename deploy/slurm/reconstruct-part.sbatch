#!/usr/bin/env bash
# One phase of one part of a large stack's reconstruction: array task I of N runs
# `reflectd reconstruct DIR --part I/N`, which does that part's next phase (fit, then
# detect and refit where the §5.3 correction needs them) once every part has finished the
# one before. Submitted once per phase, each array depending on the last
# (submit-stack.sh does it); the stack folder is on a filesystem every node sees.
#
#   sbatch --array=1-N reconstruct-part.sbatch DIR [RECIPE OPTIONS...]
#
# RECIPE OPTIONS are `reflectd reconstruct`'s (--model, --glossy-mask, --no-correction,
# --band-rows ...), the same for every phase and for the merge. REFLECTD names the
# binary where it is not on PATH.
#SBATCH --job-name=reflectd-part
#SBATCH --cpus-per-task=1
#SBATCH --output=reflectd-part-%A_%a.out
set -euo pipefail
dir=${1:?usage: sbatch --array=1-N reconstruct-part.sbatch DIR [RECIPE OPTIONS...]}
shift
count=${SLURM_ARRAY_TASK_COUNT:-$SLURM_ARRAY_TASK_MAX}
# The fit uses the cores Slurm gave this task.
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
exec "${REFLECTD:-reflectd}" reconstruct "$dir" --part "$SLURM_ARRAY_TASK_ID/$count" "$@"
