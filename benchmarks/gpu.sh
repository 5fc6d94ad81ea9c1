#!/usr/bin/env bash
# Every benchmark on CUDA, in one prepared run of under 8 minutes on one GPU, tables written to OUT_DIR.
#   benchmarks/gpu.sh [OUT_DIR]        (default: benchmarks/results-gpu)
# Frames are generated once (Waymo-sized, ~150k points) and shared by all benchmarks.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-benchmarks/results-gpu}
PY=${PYTHON:-python3}
mkdir -p "$OUT"
FRAMES=$(mktemp -d)
trap 'rm -rf "$FRAMES"' EXIT
export PYTHONWARNINGS=ignore

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/device.txt"
"$PY" - "$FRAMES" <<'PYEOF'
import sys
from pcdet_bevmae.demo.scene import write_folder
write_folder(sys.argv[1], num_frames=16, seed=0, fmt="npy", progress=False)
PYEOF

run() {  # name, then the command; each bounded so the whole script stays inside its budget
    local name=$1; shift
    echo "== $name: $*" | tee "$OUT/$name.txt"
    timeout 150 "$@" 2>&1 | grep -v -i "warn" | tee -a "$OUT/$name.txt"
}

run data_pipeline "$PY" benchmarks/data_pipeline.py --cfg_file cfgs/waymo/bevmae_pretrain.yaml --points "$FRAMES" --frames 16
for bs in 2 4; do
    run "step_overhead_b$bs" "$PY" benchmarks/step_overhead.py --cfg_file cfgs/waymo/bevmae_pretrain.yaml \
        --points "$FRAMES" --batch_size "$bs" --steps 10 --warmup 3 --device cuda
done
run step_overhead_sparse_b4 "$PY" benchmarks/step_overhead.py --cfg_file cfgs/waymo/bevmae_pretrain.yaml \
    --points "$FRAMES" --batch_size 4 --steps 10 --warmup 3 --device cuda --set MODEL.DECODER.SPARSE True
run masking_compare "$PY" benchmarks/masking_compare.py --points "$FRAMES" --batch_size 4 --steps 8 --warmup 2 \
    --device cuda --variants bev,resblock,transformer,voxel,bev_sparse
echo "tables in $OUT"
