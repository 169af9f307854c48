#!/usr/bin/env bash
# Start or continue one structsplat-lite training stage in the background; safe to run at any time.
#   tools/train_lite.sh [RUN_DIR] [THREADS] [CONFIG] [OVERRIDES...]
#       RUN_DIR   default runs/lite (relative to the repository); THREADS default 2;
#       CONFIG    default recipes/lite/scratch.yaml
# The stages of the shipped weights, in order and in the foreground: recipes/lite/reproduce.sh.
# Resumes from RUN_DIR's latest checkpoint when there is one, else starts; never runs two at once.
# With THREADS below the machine's cores the next batch is drawn ahead in a thread (data.prefetch);
# runs started by hand beside this one should pass --data.prefetch=false.
# Log: RUN_DIR.log. Stop it with kill PID (the pid it prints; checkpoints every ckpt_every steps).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN="${1:-runs/lite}"
THREADS="${2:-2}"
CONFIG="${3:-recipes/lite/scratch.yaml}"
shift $(( $# < 3 ? $# : 3 ))
if pgrep -f "structsplat_cli train" >/dev/null; then
    echo "a training run is already going: $(pgrep -af 'structsplat_cli train' | head -1)"
    exit 0
fi
mkdir -p "$(dirname "$RUN")"
RESUME=()
if [ -f "$RUN/checkpoints/latest" ]; then RESUME=(--resume); fi
OMP_NUM_THREADS="$THREADS" nohup .venv/bin/structsplat train "$CONFIG" "${RESUME[@]}" "$@" \
    --output_dir="$RUN" --quiet >>"$RUN.log" 2>&1 &
echo "training $CONFIG ${RESUME[*]:-(fresh)} in $RUN with $THREADS threads, pid $!"
