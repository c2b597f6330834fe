#!/usr/bin/env bash
# Reconstruct one large stack on a Slurm cluster in N parts: three array jobs of N tasks
# (the phases fit, detect and refit; a recipe that needs fewer phases finishes the extra
# ones at once), each starting when every task of the one before has ended well
# (afterok), then the merge. Prints the merge's job id; with WAIT=1 it waits for the
# merge to end and exits with its status.
#
#   deploy/slurm/submit-stack.sh DIR N [RECIPE OPTIONS...]
#
# Extra sbatch options (a partition, an account, a time limit) in SBATCH_OPTIONS, e.g.
# SBATCH_OPTIONS="--partition=long --time=02:00:00"; cores per part in CPUS (default 1).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
dir=${1:?usage: submit-stack.sh DIR N [RECIPE OPTIONS...]}
parts=${2:?usage: submit-stack.sh DIR N [RECIPE OPTIONS...]}
shift 2
dir=$(cd "$dir" && pwd)
# shellcheck disable=SC2086 # SBATCH_OPTIONS is a list of options
common=(--parsable --chdir="$dir" --cpus-per-task="${CPUS:-1}" ${SBATCH_OPTIONS:-})
after=()
for phase in fit detect refit; do
    job=$(sbatch "${common[@]}" "${after[@]}" --job-name="reflectd-$phase" \
        --array="1-$parts" "$here/reconstruct-part.sbatch" "$dir" "$@")
    job=${job%%;*}
    echo "phase $phase: array job $job" >&2
    after=(--dependency="afterok:$job" --kill-on-invalid-dep=yes)
done
if [ "${WAIT:-0}" = 1 ]; then
    sbatch "${common[@]}" "${after[@]}" --wait "$here/reconstruct-merge.sbatch" "$dir" "$@"
else
    sbatch "${common[@]}" "${after[@]}" "$here/reconstruct-merge.sbatch" "$dir" "$@"
fi
