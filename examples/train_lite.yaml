# structsplat-lite: the bundled default model, trained from scratch on procedural scenes (CPU, hours).
#   structsplat train examples/train_lite.yaml            # start (writes runs/lite/)
#   structsplat train examples/train_lite.yaml --resume   # continue after any stop
# Then export the last checkpoint as the bundled weights:
#   python tools/export_lite.py runs/lite
# Every key is documented in structsplat/train/config.py; deviations from the paper in docs/training.md.
model:
  preset: structsplat-lite
  weights: random
  unfreeze: [aggregator, camera_head, sem_encoder]   # no pretrained towers: everything trains
  render_backend: cpu
  render_camera_grad: false   # cameras learn from the camera loss; rendering trains the Gaussians
data:
  roots: ["synthetic:0-899999"]   # training seeds; evaluation uses 1000000 and up, never trained on
  gap: 10
  num_targets: 4
  synthetic_frames: 24
  synthetic_mipmap: false         # point-sampled textures, as this run was drawn (before session 7)
  seed: 0
loss:
  mse: 1.0
  ssim: 0.1
  lpips: 0.0        # no LPIPS weights on this machine
  depth: 0.1
  camera: 1.0       # ground-truth pose encodings (synthetic)
  depth_gt: 1.0     # ground-truth source depths (synthetic)
optim:
  lr: 2.0e-4
  weight_decay: 0.01
schedule:
  warmup_steps: 300
  stable_ratio: 0.85
  decay_ratio: 0.14
steps: 30000
batch_size: 1
log_every: 10
ckpt_every: 100
keep_checkpoints: 2
device: cpu
precision: bf16     # autocast; ~1.4x faster a step here (AMX). On a CPU without native bf16 resume with --precision=fp32
tensorboard: false
output_dir: runs/lite
eval_every: 250                          # held-out evaluation logged to metrics.jsonl (learning curves)
eval_data: ["synthetic:1000000+8"]       # held-out seeds (the quality bench uses 1000000+50)
