# structsplat-lite geometry stage, continued from train_lite_match.yaml's step 4400 with views whose
# motion their place on the path does not predict (session 7).
# Measured on train_lite_match's step 4400: its supervised head was right for 43 % of the held-out
# queries where attending to the same place in the reference scores 36 % (most patches move less
# than a patch in 10 frames), and as right on flat patches as on textured ones: it had learned the
# place, not the content. Here each frame also turns by its own random yaw and pitch (±15°) about
# its centre (data.synthetic_look_jitter; exact, rendered so), so the same place is rarely right and
# the head must match what it sees; textures are mipmapped (the default since session 7). The
# held-out evaluation keeps the plain paths (the goal's distribution). docs/training.md, session 7.
#   structsplat train examples/train_lite_match.yaml --stop_after=4400          # the start
#   structsplat train examples/train_lite_look.yaml --resume-from runs/lite-match/checkpoints/step_0004400
#   tools/train_lite.sh /work/runs/lite-look 1 examples/train_lite_look.yaml    # to continue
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
  synthetic_look_jitter: 15.0     # each frame turns by its own ±15° yaw/pitch (±5° roll) about its centre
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
output_dir: runs/lite-look
eval_every: 250
eval_data: ["synthetic:1000000+8"]
