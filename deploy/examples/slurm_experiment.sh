#!/bin/bash
# `corra experiment` as a Slurm job array: SHARDS array tasks each run one shard
# (`--shard $SLURM_ARRAY_TASK_ID/$SHARDS`, 0-based), then one job, started only when every
# task succeeded, merges their folders into the unsharded outputs (docs/experiment.md).
#
# From the repository root on a filesystem the compute nodes share, after
# `cargo build --release -p deploy`:
#
#     deploy/examples/slurm_experiment.sh submit
#     SHARDS=8 RUNS=240 SEED=3 deploy/examples/slurm_experiment.sh submit
#
# The results end in $OUT/merged; each shard's in $OUT/shard-I. Every shard and the merge
# must see the same RUNS, SEED and EXTRA (the merge refuses shards of different sweeps).
#
#SBATCH --job-name=corra-experiment
#SBATCH --cpus-per-task=2
#SBATCH --time=02:00:00
#SBATCH --output=corra-experiment-%A_%a.out
set -euo pipefail

SHARDS=${SHARDS:-4}
RUNS=${RUNS:-40}
SEED=${SEED:-1}
OUT=${OUT:-target/experiment-sweep}
CORRA=${CORRA:-target/release/corra}
# More `corra experiment` options, the same for every shard, e.g. "--providers rules --duration 40".
EXTRA=${EXTRA:-}

case "${1:-}" in
submit)
    # The variables above travel with the jobs (sbatch exports the environment).
    export SHARDS RUNS SEED OUT CORRA EXTRA
    array=$(sbatch --parsable --array=0-$((SHARDS - 1)) "$0" shard)
    sbatch --parsable --dependency=afterok:"${array%%;*}" --job-name=corra-experiment-merge \
        --cpus-per-task=1 "$0" merge
    ;;
shard)
    i=${SLURM_ARRAY_TASK_ID:?shard: run as a task of the job array (SLURM_ARRAY_TASK_ID unset)}
    # shellcheck disable=SC2086  # EXTRA is a list of options
    "$CORRA" experiment --runs "$RUNS" --seed "$SEED" $EXTRA \
        --threads "${SLURM_CPUS_PER_TASK:-1}" --shard "$i/$SHARDS" --out "$OUT/shard-$i"
    ;;
merge)
    dirs=()
    for ((i = 0; i < SHARDS; i++)); do dirs+=("$OUT/shard-$i"); done
    "$CORRA" experiment merge "${dirs[@]}" --out "$OUT/merged"
    ;;
*)
    echo "usage: $0 submit | shard | merge (shard and merge run as Slurm jobs)" >&2
    exit 2
    ;;
esac
