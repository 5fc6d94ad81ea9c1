#!/usr/bin/env bash
# tools/scripts/slurm_train.sh PARTITION JOB_NAME NGPUS --cfg_file CFG [train.py args ...]
# One task per GPU over as many nodes as needed; GPUS_PER_NODE (8), CPUS_PER_TASK (5), PORT, SRUN_ARGS to tune.
#
# Preemption and time limits (docs/preemption.md): slurm sends SIGUSR1 SIGNAL_SECONDS (120) before the job's time
# limit, and SIGTERM when it preempts the job. train.py then finishes the step on every rank, writes a checkpoint
# and exits 75 ("restart me"). On 75 this script starts the run again, which resumes from the newest checkpoint:
# inside a batch job (sbatch --requeue ... this script) it requeues that job; started from a login node it
# submits the job again, at most MAX_REQUEUES (20) times. Any other exit code is passed on.
set -uo pipefail
PARTITION=$1
JOB_NAME=$2
GPUS=$3
shift 3
HERE=$(cd "$(dirname "$0")/.." && pwd)
GPUS_PER_NODE=${GPUS_PER_NODE:-8}
CPUS_PER_TASK=${CPUS_PER_TASK:-5}
PORT=${PORT:-$(( 20000 + RANDOM % 20000 ))}
SIGNAL_SECONDS=${SIGNAL_SECONDS:-120}
MAX_REQUEUES=${MAX_REQUEUES:-20}
RESTART_CODE=75
PER_NODE=$((GPUS < GPUS_PER_NODE ? GPUS : GPUS_PER_NODE))
# A SIGTERM to this shell (slurm signals every process of a preempted job) must not end it before the ranks
# have written their checkpoint: noted, and the exit code of srun decides.
trap 'echo "slurm_train.sh: SIGTERM; waiting for the ranks to write their checkpoint" >&2' TERM

requeues=0
while true; do
    # --kill-on-bad-exit=1: if one rank dies, slurm ends the others instead of letting them wait.
    # --signal: SIGUSR1 to every task SIGNAL_SECONDS before the time limit.
    srun -p "$PARTITION" --job-name="$JOB_NAME" --gres=gpu:"$PER_NODE" \
        --ntasks="$GPUS" --ntasks-per-node="$PER_NODE" \
        --cpus-per-task="$CPUS_PER_TASK" --kill-on-bad-exit=1 --signal=USR1@"$SIGNAL_SECONDS" ${SRUN_ARGS:-} \
        python -u "$HERE/train.py" --launcher slurm --tcp_port "$PORT" "$@"
    code=$?
    if [ "$code" -ne "$RESTART_CODE" ]; then
        exit "$code"
    fi
    if [ -n "${SLURM_JOB_ID:-}" ]; then
        echo "slurm_train.sh: the run stopped for a restart (exit $code); requeueing job $SLURM_JOB_ID" >&2
        scontrol requeue "$SLURM_JOB_ID" && exit 0
        echo "slurm_train.sh: scontrol requeue $SLURM_JOB_ID failed (not a batch job, or no --requeue?)" >&2
        exit "$code"
    fi
    requeues=$((requeues + 1))
    if [ "$requeues" -gt "$MAX_REQUEUES" ]; then
        echo "slurm_train.sh: stopped for a restart $requeues times; MAX_REQUEUES=$MAX_REQUEUES reached" >&2
        exit "$code"
    fi
    echo "slurm_train.sh: the run stopped for a restart (exit $code); submitting it again" \
        "($requeues of at most $MAX_REQUEUES)" >&2
done
