# structsplat-lite, curriculum stage 2: the geometry towers alone on the camera loss.
# The first stage (examples/train_lite.yaml, every tower, rendering + camera + depth loss) left the
# camera head answering nearly the same rotation for every pair (docs/training.md, "Why the cameras
# have not been learned yet"); this stage spends the CPU on cross-view geometry only: the aggregator
# and camera head on 2 sources + 2 targets in frame order, batch 2, about a quarter of a full step.
#   structsplat train examples/train_lite_geometry.yaml --model.preset=RUN1/checkpoints/step_0001600
# (tools/train_lite.sh runs the stages in order). Every key: structsplat/train/config.py.
# Measured (session 5, 1,060 steps): the held-out rotation error stayed at the no-rotation baseline
# (docs/training.md). Not shipped.
model:
  preset: runs/lite/checkpoints/step_0001600   # the first stage's checkpoint (override with --model.preset=)
  unfreeze: [aggregator, camera_head]
  geometry_only: true
  render_backend: cpu
data:
  roots: ["synthetic:0-899999"]   # training seeds; evaluation uses 1000000 and up, never trained on
  gap: 10
  num_targets: 2
  synthetic_frames: 24
  synthetic_mipmap: false         # point-sampled textures, as this run was drawn (before session 7)
  seed: 1                         # other view draws than the first stage
loss:
  mse: 1.0
  lpips: 0.0
  camera: 1.0
  depth_gt: 0.0
optim:
  lr: 5.0e-5       # 2e-4 made the camera loss climb (0.45 -> 0.75 over 1,000 steps; docs/training.md)
  weight_decay: 0.01
schedule:
  warmup_steps: 100
  stable_ratio: 0.9
  decay_ratio: 0.09
steps: 40000
batch_size: 2
log_every: 20
ckpt_every: 200
keep_checkpoints: 2
device: cpu
precision: bf16
tensorboard: false
output_dir: runs/lite-geometry
eval_every: 500
eval_data: ["synthetic:1000000+8"]
