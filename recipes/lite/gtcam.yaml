# structsplat-lite, stages 2-4 of the shipped weights (steps 1600-8800): scratch.yaml's recipe with the
# rendering loss placing and viewing the Gaussians through the ground-truth cameras
# (model.render_cameras), so depth and appearance learn what they would with a perfect camera head; the
# camera head still learns from the camera loss. Mipmapped scenes. Stage 2 runs this file as it is from
# scratch.yaml's step 1600 (constant 2e-4 to step 3101, a cosine decay to 0 at 3700); stages 3 and 4
# continue it with longer schedules given as overrides (recipes/lite/reproduce.sh has them).
model:
  preset: structsplat-lite
  weights: random
  unfreeze: [aggregator, camera_head, sem_encoder]
  render_backend: cpu
  render_camera_grad: false
  render_cameras: ground_truth
data:
  roots: ["synthetic:0-899999"]
  gap: 10
  num_targets: 4
  synthetic_frames: 24
  synthetic_mipmap: true
  seed: 8
loss:
  mse: 1.0
  ssim: 0.1
  lpips: 0.0
  depth: 0.1
  camera: 1.0
  depth_gt: 1.0
optim:
  lr: 2.0e-4
  weight_decay: 0.01
schedule:
  warmup_steps: 300
  stable_ratio: 0.757   # 2801 steps after the warm-up
  decay_ratio: 0.162    # 599 steps
steps: 3700          # WSD: constant 2e-4 to step 3101, then a cosine decay to 0 at step 3700
batch_size: 1
log_every: 10
ckpt_every: 100
keep_checkpoints: 2
device: cpu
precision: bf16
tensorboard: false
output_dir: runs/lite/2
eval_every: 250
eval_data: ["synthetic:1000000+8"]
