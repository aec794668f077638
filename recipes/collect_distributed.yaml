# Dataset collection on many machines: TorchRL's DistributedCollector (torch.distributed, gloo).
# Each rank is one process with a batched env of num_envs envs; this process (rank 0) writes the
# dataset. The motion library and the checkpoint must be on a file system every node sees.
#   SLURM (pip install submitit), 8 GPU ranks:
#     python recipes/collect.py --recipe recipes/collect_distributed.yaml --motions /shared/amass_lib \
#         --checkpoint /shared/pulse.pt --out /shared/amass_dataset distributed.nodes=8
#   one machine, 2 ranks as local processes on the CPU (a test of the distributed path):
#     python recipes/collect.py --recipe recipes/collect_distributed.yaml distributed.launcher=mp \
#         distributed.nodes=2 num_envs=4 env.backend=mujoco env.device=cpu
collector: distributed
out_dir: runs/dataset_distributed
num_envs: 1024
steps_per_batch: 32
env:
  backend: warp
  device: cuda
distributed:
  nodes: 8
  launcher: submitit
  backend: gloo
  tcp_port: 10003
  slurm:                 # submitit executor parameters (torchrl's DEFAULT_SLURM_CONF keys)
    timeout_min: 240
    slurm_partition: train
    slurm_gpus_per_node: 1
    slurm_cpus_per_task: 8
shard_frames: 262144
flush_every_s: 300
