# structsplat-lite, the decoder trained for right cameras: train_lite.yaml continued with the rendering
# loss placing and viewing the Gaussians through the ground-truth cameras (model.render_cameras), so
# depth and appearance learn what they would with a perfect camera head; the camera head still learns
# from the camera loss. Mipmapped scenes (the default since session 7). Started from train_lite's
# step 1600 (docs/training.md, session 8). The run went to step 3000 with steps: 30000 (stable_ratio
# 0.85, decay_ratio 0.14) and was then resumed with the schedule below: the learning rate is the same
# constant 2e-4 to step 3101 either way, and the data are a function of seed and step, so this file
# describes the run exactly:
#   structsplat train examples/train_lite_gtcam.yaml --resume-from /work/runs/lite/checkpoints/step_0001600 \
#       --output_dir=/work/runs/lite-gtcam
#   tools/train_lite.sh /work/runs/lite-gtcam 1 examples/train_lite_gtcam.yaml     # to continue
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
output_dir: runs/lite-gtcam
eval_every: 250
eval_data: ["synthetic:1000000+8"]
