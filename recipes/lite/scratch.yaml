# structsplat-lite, stage 1 of the shipped weights (steps 0-1600): every tower from random weights on
# procedural scenes, rendering + camera + depth loss. recipes/lite/reproduce.sh runs it with
# --stop_after=1600 and goes on with gtcam.yaml. Every key: structsplat/train/config.py; the deviations
# from the paper's recipe: docs/training.md.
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
  synthetic_mipmap: false         # point-sampled textures, as stage 1 was drawn (the default is mipmapped)
  seed: 0
loss:
  mse: 1.0
  ssim: 0.1
  lpips: 0.0        # no LPIPS: its VGG weights were not available to the training runs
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
precision: bf16     # autocast (native on AMX / AVX512-BF16 CPUs); elsewhere pass --precision=fp32
tensorboard: false
output_dir: runs/lite/1
eval_every: 250                          # held-out evaluation logged to metrics.jsonl (learning curves)
eval_data: ["synthetic:1000000+8"]       # held-out seeds (the quality bench uses 1000000+50)
