# Fine-tune the structsplat-small decoder on the fox photos for a few steps (CPU, about a minute).
#   structsplat train examples/train_fox.yaml
#   structsplat train examples/train_fox.yaml --steps=20 --output_dir=runs/fox20   # dotted overrides
#   structsplat train examples/train_fox.yaml --resume                              # continue a run
#   structsplat eval runs/fox/checkpoints/step_0000010 examples/fox --gap 10 --targets 2
# Every key and its default (the official recipe) is documented in structsplat/train/config.py.
model:
  preset: structsplat-small
  weights: tests/fixtures/structsplat_small/weights.safetensors
  render_backend: cpu
data:
  roots: [examples/fox]
  gap: 10          # official: 2 sources 10 frames apart
  num_targets: 2   # official: 4 targets between them
  seed: 0
optim:
  lr: 1.0e-4       # official: 1e-5 (for the full model, batch 4)
schedule:
  warmup_steps: 2  # official: 100, stable 0.9, decay 0.05
steps: 10
batch_size: 1
log_every: 1
ckpt_every: 5
device: cpu
precision: fp32
output_dir: runs/fox
