# Tracker training on one GPU with the Warp backend (the shipped tracker's recipe).
motions: runs/real_lib
env:
  num_envs: 8192
  backend: warp
  device: cuda
ppo:
  horizon: 32
  minibatch_size: 32768
  epochs: 4
  lr: 5.0e-5
model:
  actor_hidden: [1024, 1024, 512, 512]
  critic_hidden: [1024, 1024, 512, 512]
iterations: 5000
checkpoint_every: 25
out_dir: runs/tracker_gpu
