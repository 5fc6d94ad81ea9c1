#!/usr/bin/env bash
# tools/scripts/slurm_train.sh PARTITION JOB_NAME NGPUS --cfg_file CFG [train.py args ...]
# One task per GPU over as many nodes as needed; GPUS_PER_NODE (8), CPUS_PER_TASK (5), PORT, SRUN_ARGS to tune.
set -euo pipefail
PARTITION=$1
JOB_NAME=$2
GPUS=$3
shift 3
HERE=$(cd "$(dirname "$0")/.." && pwd)
GPUS_PER_NODE=${GPUS_PER_NODE:-8}
CPUS_PER_TASK=${CPUS_PER_TASK:-5}
PORT=${PORT:-$(( 20000 + RANDOM % 20000 ))}
# --kill-on-bad-exit=1: if one rank dies, slurm ends the others instead of letting them wait.
srun -p "$PARTITION" --job-name="$JOB_NAME" --gres=gpu:"$((GPUS < GPUS_PER_NODE ? GPUS : GPUS_PER_NODE))" \
    --ntasks="$GPUS" --ntasks-per-node="$((GPUS < GPUS_PER_NODE ? GPUS : GPUS_PER_NODE))" \
    --cpus-per-task="$CPUS_PER_TASK" --kill-on-bad-exit=1 ${SRUN_ARGS:-} \
    python -u "$HERE/train.py" --launcher slurm --tcp_port "$PORT" "$@"
