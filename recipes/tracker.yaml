# Tracker training on the built-in demo motions, CPU-sized. For the GPU run on real motion:
#   python recipes/train_tracker.py --recipe recipes/tracker_gpu.yaml --motions runs/real_lib
motions: demo
env:
  num_envs: 16
  backend: mujoco
  device: cpu
ppo:
  horizon: 32
  minibatch_size: 256
  epochs: 4
  lr: 2.0e-5
model:
  actor_hidden: [512, 256]
  critic_hidden: [512, 256]
iterations: 200
checkpoint_every: 20
out_dir: runs/tracker
