#!/usr/bin/env bash
# Reproduce the shipped structsplat-lite weights (structsplat/weights/bundled/structsplat-lite.*) from
# random initialisation: six training stages, then the float16 export with its record.
#
#   recipes/lite/reproduce.sh [RUNS]          RUNS: the runs' folder, default runs/lite
#
# Environment: THREADS (torch threads, default 2), PRECISION (empty: each config's own; fp32 on CPUs
# without native bf16, where stages 1-4's bf16 autocast is emulated and many times slower).
# Safe to run again after any stop: each stage resumes from its latest checkpoint, and a finished
# stage ends at once. The result is RUNS/export/structsplat-lite.{safetensors,json}; copy both into
# structsplat/weights/bundled/ to ship them (or pass OUT=structsplat/weights/bundled).
#
# CPU-hours each stage took for the shipped weights (2 cores x wall time, from the runs' metrics.jsonl;
# the record in structsplat-lite.json sums them to 19.11):
#   stage  config         steps         CPU-hours
#   1      scratch.yaml   0-1600        7.15 (stages 1 and 2 together)
#   2      gtcam.yaml     1600-3700
#   3      gtcam.yaml     3700-6400     4.55
#   4      gtcam.yaml     6400-8800     3.45
#   5      surfaces.yaml  8800-10200    2.70 (its steps count from 0: 0-1400)
#   6      surfaces.yaml  10200-10700   1.26 (0-1400 of stage 5 continued to 1900)
# Data are a function of the seed and the step, so the stages draw the same batches again; float
# rounding (CPU kind, thread count) makes the weights close to, not bit-identical with, the shipped ones.
set -euo pipefail
cd "$(dirname "$0")/../.."
RUNS="${1:-runs/lite}"
OUT="${OUT:-$RUNS/export}"
THREADS="${THREADS:-2}"
STRUCTSPLAT="${STRUCTSPLAT:-.venv/bin/structsplat}"
PYTHON="${PYTHON:-.venv/bin/python}"
R=recipes/lite
EXTRA=()
if [ -n "${PRECISION:-}" ]; then EXTRA=(--precision="$PRECISION"); fi

stage() {  # stage NAME CONFIG FROM [OVERRIDES...]: start RUNS/NAME from checkpoint FROM (- for none), or resume it
    local name=$1 config=$2 from=$3
    shift 3
    local start=()
    if [ -f "$RUNS/$name/checkpoints/latest" ]; then start=(--resume)
    elif [ "$from" != - ]; then start=(--resume-from "$from"); fi
    echo "stage $name: $config ${start[*]:-(fresh)} $*"
    OMP_NUM_THREADS="$THREADS" "$STRUCTSPLAT" train "$config" "${start[@]}" "$@" "${EXTRA[@]}" \
        --output_dir="$RUNS/$name" --quiet
}

S3="--steps=6400 --schedule.stable_ratio=0.875 --schedule.decay_ratio=0.078125"
S4="--steps=8800 --schedule.stable_ratio=0.9204545454545454 --schedule.decay_ratio=0.045454545454545456"
S6="--steps=1900 --optim.lr=1.0e-4 --schedule.stable_ratio=0.6842105263157895 --schedule.decay_ratio=0.2631578947368421"

# shellcheck disable=SC2086  # the overrides are split on purpose
{
stage 1 $R/scratch.yaml - --stop_after=1600
stage 2 $R/gtcam.yaml "$RUNS/1/checkpoints/step_0001600" --stop_after=3700
stage 3 $R/gtcam.yaml "$RUNS/2/checkpoints/step_0003700" $S3
stage 4 $R/gtcam.yaml "$RUNS/3/checkpoints/step_0006400" $S4
# Stage 5 starts from the step-8800 weights as shipped then: their float16 export, and its record.
"$PYTHON" tools/export_lite.py "$RUNS/4" --out "$RUNS/step8800" --config $R/gtcam.yaml \
    --after "$RUNS/1" --after-step 1600 --after-config $R/scratch.yaml --after-overrides='' \
    --after "$RUNS/2" --after-step 3700 --after-config $R/gtcam.yaml --after-overrides='' \
    --after "$RUNS/3" --after-step 6400 --after-config $R/gtcam.yaml --after-overrides="$S3" \
    --overrides="$S4"
stage 5 $R/surfaces.yaml - --model.weights="$RUNS/step8800/structsplat-lite.safetensors"
stage 6 $R/surfaces.yaml "$RUNS/5/checkpoints/step_0001400" $S6
"$PYTHON" tools/export_lite.py "$RUNS/6" --out "$OUT" --config $R/surfaces.yaml \
    --after "$RUNS/5" --after-step 1400 --after-config $R/surfaces.yaml --overrides="$S6" \
    --from-record "$RUNS/step8800/structsplat-lite.json"
}
echo "weights and record in $OUT"
