#!/usr/bin/env bash
# One node, NGPUS processes:  tools/scripts/dist_train.sh NGPUS --cfg_file CFG [train.py args ...]
# Several nodes (run on each): NNODES=2 NODE_RANK=0 MASTER_ADDR=host0 MASTER_PORT=29500 tools/scripts/dist_train.sh 8 ...
set -euo pipefail
NGPUS=$1
shift
HERE=$(cd "$(dirname "$0")/.." && pwd)
NNODES=${NNODES:-1}
if [ "$NNODES" -eq 1 ]; then
    # A free port on this machine for the rendezvous.
    PORT=${MASTER_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("", 0)); print(s.getsockname()[1])')}
    exec torchrun --standalone --nproc_per_node="$NGPUS" --master_port="$PORT" \
        "$HERE/train.py" --launcher pytorch "$@"
fi
exec torchrun --nnodes="$NNODES" --node_rank="${NODE_RANK:?set NODE_RANK}" --nproc_per_node="$NGPUS" \
    --master_addr="${MASTER_ADDR:?set MASTER_ADDR}" --master_port="${MASTER_PORT:-29500}" \
    "$HERE/train.py" --launcher pytorch "$@"
