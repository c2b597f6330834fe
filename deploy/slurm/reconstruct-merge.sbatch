#!/usr/bin/env bash
# The last step of a large stack's reconstruction in parts: `reflectd reconstruct DIR
# --merge` assembles the parts' maps (bit for bit those of a single run) into
# DIR/results/, once every part has finished every phase (it names the parts missing
# otherwise). Submitted by submit-stack.sh after the phases' arrays.
#
#   sbatch reconstruct-merge.sbatch DIR [RECIPE OPTIONS...]
#SBATCH --job-name=reflectd-merge
#SBATCH --cpus-per-task=1
#SBATCH --output=reflectd-merge-%j.out
set -euo pipefail
dir=${1:?usage: sbatch reconstruct-merge.sbatch DIR [RECIPE OPTIONS...]}
shift
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
exec "${REFLECTD:-reflectd}" reconstruct "$dir" --merge "$@"
