# structsplat-lite, stages 5-6 of the shipped weights (steps 8800-10700): gtcam.yaml's recipe from the
# step-8800 weights in their float16 export (a new AdamW, hence a warm-up; steps counted from 0 again),
# each procedural scene scaled by the mean depth of the source pixels that see a surface
# (data.synthetic_scale: surfaces) rather than of every pixel: under an open sky that mean is mostly the
# dome, whose radius is drawn per scene and cannot be seen in the images. Stage 5 runs this file as it is
# (2e-4 to step 1100, a cosine decay to 0 at step 1400); stage 6 decays once more from 1e-4 over 500 steps
# (overrides in recipes/lite/reproduce.sh). New data seed (14).
model:
  preset: structsplat-lite
  weights: null        # the bundled weights; reproduce.sh passes the step-8800 export instead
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
  synthetic_scale: surfaces
  seed: 14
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
  warmup_steps: 100
  stable_ratio: 0.7142857142857143   # 1000 steps after the warm-up
  decay_ratio: 0.21428571428571427   # 300 steps
steps: 1400
batch_size: 1
log_every: 10
ckpt_every: 100
keep_checkpoints: 2
device: cpu
precision: fp32   # these stages ran on a CPU without native bf16, where autocast is many times slower
tensorboard: false
output_dir: runs/lite/5
eval_every: 250
eval_data: ["synthetic:1000000+8"]
