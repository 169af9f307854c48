# structsplat-lite, session 14's trial: the shipped recipe (train_lite_gtcam.yaml) continued from the
# shipped weights (step 8800; a new AdamW, so a warm-up) with each procedural scene scaled by the mean
# depth of the source pixels that see a surface (data.synthetic_scale: surfaces), not of every pixel:
# under an open sky that mean was mostly the dome's radius, drawn per scene (25-40 m) and invisible in
# the images, so every depth and camera move of an open scene was scaled at random (docs/training.md,
# session 14). 2e-4 to step 1100, then a cosine decay to 0 at step 1400 (steps counted from the start of
# this run). New data seed (14): batches no earlier run drew in this order. Ran once (1.3 h at one
# thread): held-out AbsRel 0.158 -> 0.153, rotation 5.83 -> 5.83 deg, PSNR 25.33 -> 24.89 dB. It started
# from the step-8800 weights (sha256 67bfc55c...; git show 69b7a7c:structsplat/weights/bundled/...).
#   tools/train_lite.sh /work/runs/lite-surfaces 1 examples/train_lite_surfaces.yaml   (start or continue)
# Then a second decay, the shipped step 10,700 (held-out AbsRel 0.149, rotation 5.19 deg, 24.97 dB):
#   structsplat train examples/train_lite_surfaces.yaml --resume-from /work/runs/lite-surfaces/checkpoints/step_0001400 \
#       --steps=1900 --optim.lr=1.0e-4 --schedule.stable_ratio=0.6842105263157895 \
#       --schedule.decay_ratio=0.2631578947368421 --output_dir=/work/runs/lite-surfaces2
# structsplat/weights/bundled/structsplat-lite.json has the whole chain and the export command.
model:
  preset: structsplat-lite
  weights: null        # the bundled weights (structsplat/weights/bundled/structsplat-lite.safetensors)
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
precision: fp32   # bf16 is emulated on CPUs without AVX-512 BF16 (this AMD EPYC): many times slower
tensorboard: false
output_dir: runs/lite-surfaces
eval_every: 250
eval_data: ["synthetic:1000000+8"]
