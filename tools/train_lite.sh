#!/usr/bin/env bash
# Start or continue a structsplat-lite training stage in the background; safe to run at any time.
#   tools/train_lite.sh [RUN_DIR] [THREADS] [CONFIG] [OVERRIDES...]
#       RUN_DIR   default /work/runs/lite (outside the work tree); THREADS default 2;
#       CONFIG    default examples/train_lite.yaml
# The curriculum (docs/training.md) as run here:
#   stage 1: tools/train_lite.sh /work/runs/lite 2 examples/train_lite.yaml --stop_after=1600
#   stage 2: tools/train_lite.sh /work/runs/lite-geometry 2 examples/train_lite_geometry.yaml \
#                --model.preset=/work/runs/lite-stage1-step_0001600      (a copy of stage 1's step 1600)
#   a second start (geometry from scratch, larger LayerScales; docs/training.md):
#            tools/train_lite.sh /work/runs/lite-scratch 2 examples/train_lite_scratch.yaml
#   a third start (cross-view matching supervised; docs/training.md, session 6):
#            tools/train_lite.sh /work/runs/lite-match 1 examples/train_lite_match.yaml
#   its continuation with each frame's own look jitter (session 7; first start, from step 4400):
#            .venv/bin/structsplat train examples/train_lite_look.yaml \
#                --resume-from /work/runs/lite-match/checkpoints/step_0004400 --output_dir=/work/runs/lite-look
#            tools/train_lite.sh /work/runs/lite-look 1 examples/train_lite_look.yaml      (to continue)
#   the decoder for right cameras (session 8; the shipped weights since then), from stage 1's step 1600:
#            .venv/bin/structsplat train examples/train_lite_gtcam.yaml \
#                --resume-from /work/runs/lite/checkpoints/step_0001600 --output_dir=/work/runs/lite-gtcam
#            tools/train_lite.sh /work/runs/lite-gtcam 1 examples/train_lite_gtcam.yaml    (to continue)
#   its continuation past the decayed step 3700 (sessions 8-9): 2e-4 again from step 3700 to 5900, then
#   a cosine decay to 0 at step 6400 (begun with --steps=9000 --schedule.stable_ratio=0.85
#   --schedule.decay_ratio=0.14 and resumed at steps 3900 and 5800 with shorter schedules; the learning
#   rate is the constant 2e-4 to step 5900 under all three, and the data are a function of seed and
#   step, so this command describes the run):
#            .venv/bin/structsplat train examples/train_lite_gtcam.yaml \
#                --resume-from /work/runs/lite-gtcam/checkpoints/step_0003700 --steps=6400 \
#                --schedule.stable_ratio=0.875 --schedule.decay_ratio=0.078125 --output_dir=/work/runs/lite-gtcam2
#            tools/train_lite.sh /work/runs/lite-gtcam2 1 examples/train_lite_gtcam.yaml --steps=6400 \
#                --schedule.stable_ratio=0.875 --schedule.decay_ratio=0.078125             (to continue)
#   session 10, two runs from the shipped step 6400, side by side (1 thread each; the same data, step for step):
#   the same recipe on, constant 2e-4 to step 8400, then a cosine decay to 0 at step 8800:
#            .venv/bin/structsplat train examples/train_lite_gtcam.yaml \
#                --resume-from /work/runs/lite-gtcam2/checkpoints/step_0006400 --steps=8800 \
#                --schedule.stable_ratio=0.9204545454545454 --schedule.decay_ratio=0.045454545454545456 \
#                --output_dir=/work/runs/lite-gtcam3
#   and the trial of the scale-invariant log-depth term (its schedule is in the config):
#            .venv/bin/structsplat train examples/train_lite_depth.yaml \
#                --resume-from /work/runs/lite-gtcam2/checkpoints/step_0006400 --output_dir=/work/runs/lite-depth
#   the same recipe on from the shipped step 8800, 2e-4 to step 10800, then a cosine decay to 0 at step
#   11200, measured in session 11 and not shipped (docs/benchmarks.md); begun at the end of session 10
#   with --steps=12000 --schedule.stable_ratio=0.9333333333333333 --schedule.decay_ratio=0.041666666666666664
#   and resumed at step 9500 with the schedule below (the learning rate is the constant 2e-4 to step
#   10800 under both):
#            .venv/bin/structsplat train examples/train_lite_gtcam.yaml \
#                --resume-from /work/runs/lite-gtcam3/checkpoints/step_0008800 --steps=11200 \
#                --schedule.stable_ratio=0.9375 --schedule.decay_ratio=0.03571428571428571 \
#                --output_dir=/work/runs/lite-gtcam4
#            tools/train_lite.sh /work/runs/lite-gtcam4 1 examples/train_lite_gtcam.yaml --steps=11200 \
#                --schedule.stable_ratio=0.9375 --schedule.decay_ratio=0.03571428571428571   (to continue)
#   session 12, the same from step 8800 with the sky's depth known only as a band (data.synthetic_sky_depth),
#   2e-4 to step 10000, then a cosine decay to 0 at 10400; measured and not shipped (docs/benchmarks.md):
#            .venv/bin/structsplat train examples/train_lite_gtcam.yaml \
#                --resume-from /work/runs/lite-gtcam3/checkpoints/step_0008800 --steps=10400 \
#                --schedule.stable_ratio=0.9326923076923077 --schedule.decay_ratio=0.038461538461538464 \
#                --data.synthetic_sky_depth=false --output_dir=/work/runs/lite-sky
#   session 14, from the step-8800 weights (a fresh optimiser, its steps counted from 0) with each
#   procedural scene scaled by its surfaces' mean depth (data.synthetic_scale), then a second decay: the
#   shipped step 10,700 (the second command is in examples/train_lite_surfaces.yaml):
#            tools/train_lite.sh /work/runs/lite-surfaces 1 examples/train_lite_surfaces.yaml
#   exported with: python tools/export_lite.py /work/runs/lite-surfaces2 --config examples/train_lite_surfaces.yaml
#       --from-record STEP8800.json --after /work/runs/lite-surfaces --after-step 1400
#       --after-config examples/train_lite_surfaces.yaml --overrides="--steps=1900 ..." (the record has it whole)
#   session 15, a third decay from the shipped step 10,700 (stage 2's step 1900): worse on the development
#   cases on every figure, not shipped (docs/training.md, session 15):
#            OMP_NUM_THREADS=1 .venv/bin/structsplat train examples/train_lite_surfaces.yaml \
#                --resume-from /work/runs/lite-surfaces2/checkpoints/step_0001900 --steps=2400 --optim.lr=1.0e-4 \
#                --schedule.stable_ratio=0.75 --schedule.decay_ratio=0.20833333333333334 \
#                --output_dir=/work/runs/lite-surfaces3
# Resumes from RUN_DIR's latest checkpoint when there is one, else starts; never runs two at once.
# With THREADS below the machine's cores the next batch is drawn ahead in a thread (data.prefetch);
# runs started by hand beside this one should pass --data.prefetch=false.
# Log: RUN_DIR.log. Stop with: pkill -f "structsplat_cli train"  (checkpoints every ckpt_every steps).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN="${1:-/work/runs/lite}"
THREADS="${2:-2}"
CONFIG="${3:-examples/train_lite.yaml}"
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
