# Tracker training on one GPU with the Warp backend (the shipped tracker's recipe).
motions: runs/real_lib
env:
  num_envs: 16384
  backend: warp
  device: cuda
ppo:
  horizon: 32
  minibatch_size: 32768
  epochs: 4
  lr: 5.0e-5
model:
  # the policy mean = the action that PD-targets the reference's next pose + the MLP: starts at
  # 8.9 steps before termination instead of 1.8 and learns faster in the same frames
  # (CPU comparison in BENCHMARKS.md, tracker)
  residual: true
  actor_hidden: [1024, 1024, 512, 512]
  critic_hidden: [1024, 1024, 512, 512]
iterations: 5000
checkpoint_every: 25
out_dir: runs/tracker_gpu
task:
  reward:
    # PHC's 0.0005 made the power penalty -1.4 per step against +0.3 of the position term in
    # the first 15 M frames (the step reward then sits at its clamp, 0, and teaches nothing):
    # off for the short budget of the shipped run (docs: BENCHMARKS.md, tracker)
    w_power: 0.0
