# Latent action space (PULSE) distilled from a tracker on the built-in demo motions, CPU-sized.
#   python recipes/train_pulse.py --teacher runs/tracker/last.pt
# The defaults (PulseModelCfg) are the paper's network sizes; this recipe shrinks them for the CPU.
teacher: runs/tracker/last.pt
motions: demo
env:
  num_envs: 16
  backend: mujoco
  device: cpu
model:
  encoder_hidden: [256, 256]
  prior_hidden: [256, 256]
  decoder_hidden: [512, 256]
horizon: 32
epochs: 2
num_minibatches: 2
lr: 5.0e-4
iterations: 200
checkpoint_every: 20
out_dir: runs/pulse
