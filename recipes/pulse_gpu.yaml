# PULSE distillation on one GPU with the Warp backend (the shipped latent model's recipe).
#   python recipes/train_pulse.py --recipe recipes/pulse_gpu.yaml --teacher TRACKER --motions LIB
# Networks narrower than the paper's (1536-1024-512 / 3096-2048-1024) so the fp16 export fits
# the 10 MB shipping budget (4.4 M parameters).
motions: runs/real_lib
env:
  num_envs: 8192
  backend: warp
  device: cuda
model:
  encoder_hidden: [1024, 512]
  prior_hidden: [1024, 512]
  decoder_hidden: [1024, 1024, 512]
horizon: 32
epochs: 2
num_minibatches: 8
lr: 5.0e-4
iterations: 100000
checkpoint_every: 25
out_dir: runs/pulse_gpu
loss:
  kl_anneal_iterations: 150
