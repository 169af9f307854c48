# structsplat-lite, a second start: the geometry towers from scratch with LayerScales that can act.
# The first recipe (train_lite.yaml, then train_lite_geometry.yaml) kept VGGT's LayerScale of 0.01,
# and after 1,600 steps every aggregator block still added about 1 % of its output: the camera head
# answered the same pose for every pair (docs/training.md). Here the aggregator and camera head start
# from random weights with LayerScales of 0.1 (CaiT's value for shallow stacks), no weight decay on
# LayerScales, norms, biases and tokens, and train on the camera loss alone (geometry stage) first.
#   structsplat train examples/train_lite_scratch.yaml            # --resume to continue
# Measured (session 5): it learned the mean pose, then went unstable after step 2,000 at lr 1e-4;
# the held-out rotation error never left the no-rotation baseline (docs/training.md). Not shipped.
model:
  preset: structsplat-lite
  weights: random
  layer_scale: 0.1
  unfreeze: [aggregator, camera_head]
  geometry_only: true
  render_backend: cpu
data:
  roots: ["synthetic:0-899999"]   # training seeds; evaluation uses 1000000 and up, never trained on
  gap: 10
  num_targets: 2
  synthetic_frames: 24
  synthetic_mipmap: false         # point-sampled textures, as this run was drawn (before session 7)
  seed: 2
loss:
  lpips: 0.0
  camera: 1.0
  depth_gt: 0.0
optim:
  lr: 1.0e-4
  weight_decay: 0.05
  decay_matrices_only: true
schedule:
  warmup_steps: 500
  stable_ratio: 0.9
  decay_ratio: 0.09
steps: 60000
batch_size: 2
log_every: 20
ckpt_every: 200
keep_checkpoints: 2
device: cpu
precision: bf16
tensorboard: false
output_dir: runs/lite-scratch
eval_every: 500
eval_data: ["synthetic:1000000+8"]
