#!/usr/bin/env bash
# Pre-trained against random init, each at its best encoder lr, chosen on validation frames and then scored once on
# test frames (docs/transfer_study.md, seventh round):
#
#   tools/scripts/fair_comparison.sh OUT
#
# Settings come from the environment (defaults: the generated scenes of `make probe-finetune-data`):
#   CFG CKPT LABELLED VALIDATION TEST   the config, the pre-training checkpoint and the three DATA_PATHs
#   STEPS (72) GRID (2e-4,6.7e-4,2e-3)  the schedule and the encoder lrs every init runs at on validation
#   VAL_POINTS (8) VAL_SEEDS (2)        labelled frames and seeds of the validation grid
#   TEST_POINTS (2,4,8) TEST_SEEDS (5)  the same on the test frames
#   EVAL_EVERY (24)                     validation runs score the held-out frames every this many steps too
#   LONGER (1)                          0: no 2 x STEPS run; both inits keep STEPS (the eighth round)
#   MIN_BOX_MAP (0)                     both inits' validation box_map at their rates must reach it, or no test runs
#   RATES                               e.g. pretrained=2e-3,random=6.7e-4: each init's rate, chosen before; no grid
#   EXTRA                               more tools/probe.py arguments, last (e.g. --classes car, --set ...)
# 1. Validation: each init at every lr of GRID (two processes), and --report chooses the lr per init.
# 2. Random init at its lr for 2 x STEPS on validation: if its mean box_map is higher than at STEPS, its test runs
#    ("each at its best") get 2 x STEPS. The pre-trained init's test runs start meanwhile.
# 3. Test: pre-trained at its lr; random init at that lr ("same rate") and at its own ("each at its best"), one file
#    per init and seed; the report joins them. Every file lands in OUT (JSON runs, logs, the reports as text), and a
#    run whose file is there is not run again.
# With LONGER=0, step 2 is left out and step 3 runs each init at its own rate only, the two inits of a seed side by
# side (test_report.txt: "each at its best"); random init at the pre-trained rate ("same rate") follows when the
# rates differ (test_random_same_s*.json, test_same_rate_report.txt).
set -euo pipefail
if [ $# -ne 1 ]; then
    echo "usage: $0 OUT   (settings from the environment; see the header)" >&2
    exit 2
fi
OUT=$1
REPO=$(cd "$(dirname "$0")/../.." && pwd)
PY=${PYTHON:-$REPO/.venv/bin/python}
CFG=${CFG:-cfgs/demo/bevmae_demo.yaml}
CKPT=${CKPT:-output/probe_finetune/pretrain/full/ckpt/checkpoint_epoch_8.pth}
LABELLED=${LABELLED:-data/finetune/labelled}
VALIDATION=${VALIDATION:-data/finetune/validation}
TEST=${TEST:-data/finetune/test5}
STEPS=${STEPS:-72}
GRID=${GRID:-2e-4,6.7e-4,2e-3}
VAL_POINTS=${VAL_POINTS:-8}
VAL_SEEDS=${VAL_SEEDS:-2}
TEST_POINTS=${TEST_POINTS:-2,4,8}
TEST_SEEDS=${TEST_SEEDS:-5}
EVAL_EVERY=${EVAL_EVERY:-24}
LONGER=${LONGER:-1}
MIN_BOX_MAP=${MIN_BOX_MAP:-0}
RATES=${RATES:-}
EXTRA=${EXTRA:-}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p "$OUT"
for f in "$CKPT" "$CFG"; do
    [ -f "$f" ] || { echo "$0: $f not found" >&2; exit 2; }
done

# shellcheck disable=SC2086
probe() { "$PY" "$REPO/tools/probe.py" --cfg_file "$CFG" --data "$LABELLED" --finetune --draw_frames \
    --batch_size 2 --lr 0.002 --compare "$CKPT" "$@" $EXTRA; }

# Each run's file is kept: a step whose files exist is not run again (a stopped study resumes where it was).
run_to() {  # run_to FILE probe-args...: the run unless FILE exists
    local file=$1; shift
    [ -f "$file" ] || probe "$@" --json "$file" > "${file%.json}.log" 2>&1
}

echo "== 1. validation grid (${RATES:-$GRID}), $VAL_POINTS labelled frames, $VAL_SEEDS seeds, $STEPS steps"
for init in pretrained random; do
    rates=$GRID
    if [ -n "$RATES" ]; then rates=${RATES#*"$init"=}; rates=${rates%%,*}; fi
    run_to "$OUT/val_$init.json" --val_data "$VALIDATION" --steps "$STEPS" --eval_every "$EVAL_EVERY" \
        --train_frames "$VAL_POINTS" --seed 0 --seeds "$VAL_SEEDS" --encoder_lr "$rates" --inits $init &
done
wait
"$PY" "$REPO/tools/probe.py" --report "$OUT/val_pretrained.json" "$OUT/val_random.json" | tee "$OUT/val_report.txt"
CHOICE=${RATES:-$(grep -o 'best_encoder_lr pretrained=[^ ]*' "$OUT/val_report.txt" | cut -d' ' -f2)}
RANDOM_LR=${CHOICE##*random=}
PRETRAINED_LR=${CHOICE%%,*}
PRETRAINED_LR=${PRETRAINED_LR#pretrained=}
LONG=$((2 * STEPS))
LAST_SEED=$((TEST_SEEDS - 1))

if [ "$LONGER" = 0 ]; then
    "$PY" - "$OUT/val_pretrained.json" "$OUT/val_random.json" "$PRETRAINED_LR" "$RANDOM_LR" "$MIN_BOX_MAP" \
        <<'PY' | tee "$OUT/val_gate.txt"
import json, sys
paths, rates, floor = sys.argv[1:3], [float(v) for v in sys.argv[3:5]], float(sys.argv[5])
ok = True
for path, rate in zip(paths, rates):
    runs = [r for r in json.load(open(path))["runs"] if abs(r["encoder_lr"] - rate) < 1e-12]
    box = sum(r["box_map"] for r in runs) / len(runs)
    curve = [(c["step"], round(c["box_map"], 4)) for r in runs for c in r.get("score_curve", [])]
    loss = [round(r["loss_last"], 3) for r in runs]
    print(f"{runs[0]['init']} at {rate:g}: box_map {box:.4f} (floor {floor:g}), curve {curve}, final loss {loss}")
    ok = ok and box >= floor
print("both inits detect: the test runs" if ok else "an init below the floor: no test runs (not informative)")
sys.exit(0 if ok else 3)
PY
    echo "== 3. test: each init at its own rate, $STEPS steps, the two inits of a seed side by side"
    for s in $(seq 0 "$LAST_SEED"); do
        run_to "$OUT/test_pretrained_s$s.json" --val_data "$TEST" --steps "$STEPS" --train_frames "$TEST_POINTS" \
            --seed "$s" --seeds 1 --encoder_lr "$PRETRAINED_LR" --inits pretrained & first=$!
        run_to "$OUT/test_random_s$s.json" --val_data "$TEST" --steps "$STEPS" --train_frames "$TEST_POINTS" \
            --seed "$s" --seeds 1 --encoder_lr "$RANDOM_LR" --inits random & second=$!
        wait "$first"; wait "$second"
    done
    "$PY" "$REPO/tools/probe.py" --report "$OUT"/test_pretrained_s*.json "$OUT"/test_random_s*.json \
        | tee "$OUT/test_report.txt"
    [ "$PRETRAINED_LR" != "$RANDOM_LR" ] || exit 0
    echo "== 4. same rate: random init at $PRETRAINED_LR, even and odd seeds side by side"
    for parity in 0 1; do
        (for s in $(seq "$parity" 2 "$LAST_SEED"); do
            run_to "$OUT/test_random_same_s$s.json" --val_data "$TEST" --steps "$STEPS" \
                --train_frames "$TEST_POINTS" --seed "$s" --seeds 1 --encoder_lr "$PRETRAINED_LR" --inits random \
                || exit 1
        done) & lanes[parity]=$!
    done
    wait "${lanes[0]}"; wait "${lanes[1]}"
    "$PY" "$REPO/tools/probe.py" --report "$OUT"/test_pretrained_s*.json "$OUT"/test_random_same_s*.json \
        | tee "$OUT/test_same_rate_report.txt"
    exit 0
fi

echo "== 2. random init at $RANDOM_LR for $LONG steps on validation; the pre-trained test runs meanwhile"
run_to "$OUT/val_random_long.json" --val_data "$VALIDATION" --steps "$LONG" --eval_every 24 \
    --train_frames "$VAL_POINTS" --seed 0 --seeds "$VAL_SEEDS" --encoder_lr "$RANDOM_LR" --inits random &
LONG_PID=$!
(for s in $(seq 0 "$LAST_SEED"); do
    run_to "$OUT/test_pretrained_s$s.json" --val_data "$TEST" --steps "$STEPS" --train_frames "$TEST_POINTS" \
        --seed "$s" --seeds 1 --best_encoder_lr "$CHOICE" --inits pretrained || exit 1
done) &
wait "$LONG_PID"
"$PY" "$REPO/tools/probe.py" --report "$OUT/val_random_long.json" | tee "$OUT/val_random_long_report.txt"
RANDOM_STEPS=$("$PY" - "$OUT/val_random.json" "$OUT/val_random_long.json" "$RANDOM_LR" "$STEPS" "$LONG" <<'PY'
import json, sys
import numpy as np
short, long_, rate, steps, more = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
def mean(path):
    return np.mean([r["box_map"] for r in json.load(open(path))["runs"] if abs(r["encoder_lr"] - rate) < 1e-12])
a, b = mean(short), mean(long_)
print(more if b > a else steps)
print(f"random init at {rate:g}: box_map {a:.4f} after {steps} steps, {b:.4f} after {more}", file=sys.stderr)
PY
)
CHOICE_TEST=$CHOICE
[ "$RANDOM_STEPS" = "$STEPS" ] || CHOICE_TEST="$CHOICE,random_steps=$RANDOM_STEPS"
echo "test choice: $CHOICE_TEST" | tee "$OUT/choice.txt"

echo "== 3. random-init test runs ($CHOICE_TEST): even and odd seeds side by side, a file per seed"
for parity in 0 1; do
    (for s in $(seq "$parity" 2 "$LAST_SEED"); do
        run_to "$OUT/test_random_s$s.json" --val_data "$TEST" --steps "$STEPS" --train_frames "$TEST_POINTS" \
            --seed "$s" --seeds 1 --best_encoder_lr "$CHOICE_TEST" --inits random || exit 1
    done) &
done
wait  # the pre-trained lane too
"$PY" "$REPO/tools/probe.py" --report "$OUT"/test_pretrained_s*.json "$OUT"/test_random_s*.json \
    | tee "$OUT/test_report.txt"
