#!/usr/bin/env bash
# The GPU acceptance run: every path only a GPU takes, in one prepared script of under 10 minutes on one GPU.
#   benchmarks/gpu.sh [OUT_DIR]                     (default: benchmarks/results-gpu)
#   DEVICE=cpu SMALL=1 benchmarks/gpu.sh OUT_DIR    rehearses the same script on a CPU (gloo instead of nccl)
# Parts: AMP and fp32 pre-training steps on Waymo-sized frames, dense vs SPARSE decoder outputs and gradients
# (benchmarks/gpu_checks.py); a one-process DDP run with --use_amp through tools/scripts/dist_train.sh (nccl);
# step_overhead.py for the dense and the SPARSE decoder; the data pipeline. Each part is time-bounded; the
# summary table comes last and the script exits 1 if any part failed.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=$(mkdir -p "${1:-benchmarks/results-gpu}" && cd "${1:-benchmarks/results-gpu}" && pwd)
PY=${PYTHON:-python3}
DEVICE=${DEVICE:-cuda}
SMALL=${SMALL:-0}
export PYTHONWARNINGS=ignore
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

if [ "$DEVICE" = cuda ]; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/device.txt"
    BACKEND=nccl
else
    echo "cpu rehearsal ($(nproc) cores)" | tee "$OUT/device.txt"
    BACKEND=gloo
fi
CFG=cfgs/waymo/bevmae_pretrain.yaml
if [ "$SMALL" = 1 ]; then CFG=cfgs/demo/bevmae_demo.yaml; fi
"$PY" - "$WORK" "$SMALL" <<'PYEOF'
import sys
from pcdet_bevmae.demo import write_folder
small = sys.argv[2] == "1"
beams = dict(num_beams=16, azimuth_steps=512) if small else {}
write_folder(sys.argv[1] + "/frames", num_frames=4, seed=0, fmt="npy", progress=False, **beams)      # Waymo-sized
write_folder(sys.argv[1] + "/demo", num_frames=8, seed=1, fmt="bin", num_beams=16, azimuth_steps=512, progress=False)
PYEOF

NAMES=(); RESULTS=(); FAILED=0
part() {  # name, seconds allowed, command...: its output in OUT/name.txt, its last line in the summary
    local name=$1 limit=$2; shift 2
    echo "== $name: $*" | tee "$OUT/$name.txt"
    timeout "$limit" "$@" 2>&1 | grep -v -i "warn" >> "$OUT/$name.txt"
    local rc=${PIPESTATUS[0]}
    tail -n 12 "$OUT/$name.txt"
    NAMES+=("$name")
    if [ "$rc" -eq 0 ]; then RESULTS+=("ok | $(tail -n 1 "$OUT/$name.txt")"); else RESULTS+=("FAIL (exit $rc)"); FAILED=1; fi
}

ddp_run() {
    tools/scripts/dist_train.sh 1 --cfg_file cfgs/demo/bevmae_demo.yaml --use_amp --epochs 1 --workers 2 \
        --output_dir "$WORK/ddp" --no_progress --set DATA_CONFIG.DATASET FolderDataset \
        DATA_CONFIG.DATA_PATH "$WORK/demo" DATA_CONFIG.SAMPLED_INTERVAL.train 1 > "$WORK/ddp.log" 2>&1
    local rc=$?
    cat "$WORK/ddp.log"
    [ "$rc" -eq 0 ] || return "$rc"
    grep -q "world size 1 ($BACKEND)" "$WORK/ddp.log" || { echo "not a $BACKEND run"; return 1; }
    grep -q "AMP on $DEVICE" "$WORK/ddp.log" || { echo "AMP was not on"; return 1; }
    echo "ddp: 1 rank, $BACKEND, $(grep -o 'AMP on [^;]*' "$WORK/ddp.log"), $(grep -o 'mean loss [0-9.]* over [0-9]* iterations' "$WORK/ddp.log")"
}

part gpu_checks 150 "$PY" benchmarks/gpu_checks.py --cfg_file "$CFG" --points "$WORK/frames" --device "$DEVICE"
export -f ddp_run
export WORK BACKEND DEVICE
part ddp_amp 120 bash -c ddp_run
part step_overhead 90 "$PY" benchmarks/step_overhead.py --cfg_file "$CFG" --points "$WORK/frames" --batch_size 2 \
    --steps 5 --warmup 2 --device "$DEVICE"
part step_overhead_sparse 90 "$PY" benchmarks/step_overhead.py --cfg_file "$CFG" --points "$WORK/frames" \
    --batch_size 2 --steps 5 --warmup 2 --device "$DEVICE" --set MODEL.DECODER.SPARSE True
part data_pipeline 60 "$PY" benchmarks/data_pipeline.py --cfg_file "$CFG" --points "$WORK/frames" --frames 4

{
    echo "| part | result |"
    echo "|---|---|"
    for i in "${!NAMES[@]}"; do echo "| ${NAMES[$i]} | ${RESULTS[$i]} |"; done
} | tee "$OUT/summary.md"
exit "$FAILED"
