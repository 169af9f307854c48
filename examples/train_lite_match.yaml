# structsplat-lite, geometry from scratch with cross-view matching supervised (session 6).
# Three earlier starts (train_lite.yaml, train_lite_geometry.yaml, train_lite_scratch.yaml) left the
# camera head at "no rotation": the nine pose numbers per view were too weak a signal for the global
# attention to discover cross-view matching at this budget; on a toy (a view and its copy shifted by
# whole patches) the camera loss alone learned nothing in 4,800 pairs. Here one head of the second
# global-attention block is told, for every patch of every other view, which reference patch shows
# the same surface point (loss.attention_match; exact from the procedural scenes' depths and
# cameras; structsplat/train/correspondence.py), beside the camera loss (docs/training.md).
#   structsplat train examples/train_lite_match.yaml            # --resume to continue
#   tools/train_lite.sh /work/runs/lite-match 1 examples/train_lite_match.yaml
# Measured (session 6, 4,580 steps): on the toy of bench/pose_learnability.py this supervision makes
# the camera learn (7.6 -> 5.4 deg); on these scenes the supervised head found the right reference
# patch for 10-14 % of the queries to step 1,000 and 32-44 % from step 2,500, while the held-out
# rotation error stayed at the no-rotation baseline (docs/training.md, "Can the towers learn a pose
# at all?"). Not shipped. Resume: tools/train_lite.sh /work/runs/lite-match 1 examples/train_lite_match.yaml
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
  seed: 3
loss:
  lpips: 0.0
  camera: 1.0
  depth_gt: 0.0
  attention_match: 1.0
  attention_match_layer: 1
optim:
  lr: 1.0e-4
  weight_decay: 0.05
  decay_matrices_only: true
schedule:
  warmup_steps: 300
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
output_dir: runs/lite-match
eval_every: 250
eval_data: ["synthetic:1000000+8"]
