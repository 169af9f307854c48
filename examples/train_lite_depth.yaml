# structsplat-lite, a trial of a depth term (session 10): train_lite_gtcam.yaml's recipe continued from
# the shipped step 6400 with the scale-invariant log-depth term added (weight 2), for 1,300 steps. Why:
# the lite model's depth maps are flat (their log-depth spread is a median 0.64 of the truth's;
# docs/training.md, session 10), and the relative L1 term has not fixed that in 6,400 steps.
#   structsplat train examples/train_lite_depth.yaml \
#       --resume-from /work/runs/lite-gtcam2/checkpoints/step_0006400 --output_dir=/work/runs/lite-depth
#   tools/train_lite.sh /work/runs/lite-depth 1 examples/train_lite_depth.yaml   # to continue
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
  depth_spread: 2.0   # the scale-invariant log-depth term (structsplat.train.losses.log_depth_spread)
optim:
  lr: 2.0e-4
  weight_decay: 0.01
schedule:
  warmup_steps: 300
  stable_ratio: 0.922077922   # 7100 steps after the warm-up
  decay_ratio: 0.038961039    # 300 steps
steps: 7700          # WSD: constant 2e-4 to step 7400, then a cosine decay to 0 at step 7700
batch_size: 1
log_every: 10
ckpt_every: 100
keep_checkpoints: 2
device: cpu
precision: bf16
tensorboard: false
output_dir: runs/lite-depth
eval_every: 250
eval_data: ["synthetic:1000000+8"]
