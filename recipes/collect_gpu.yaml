# Dataset collection on one GPU (MuJoCo Warp): one worker with many envs.
#   python recipes/collect.py --recipe recipes/collect_gpu.yaml --motions runs/amass_lib \
#       --checkpoint runs/pulse/last.pt --out runs/amass_dataset
motions: demo
out_dir: runs/dataset_gpu
workers: 1
num_envs: 2048
collector: sync
steps_per_batch: 32
env:
  backend: warp
  device: cuda
shard_frames: 262144
flush_every_s: 300
