# Dataset collection on the CPU: every source motion tracked once through the latent space.
#   python recipes/collect.py --workers 2
# With no --checkpoint, the shipped latent model (uniphys_rl/assets/pulse.pt) is used.
motions: demo
out_dir: runs/dataset
workers: 1
num_envs: 8              # per worker (fewer when there are fewer motions to share out)
collector: sync          # sync | async (processes of this machine) | distributed
steps_per_batch: 32
threads_per_worker: 1
success_threshold_m: 0.5
env:
  backend: mujoco
  device: cpu
shard_frames: 65536
flush_every_s: 600
