# Play the controller on a GPU: MuJoCo Warp physics, 64 envs in parallel (each its own goal).
#   python recipes/play.py --recipe recipes/play_gpu.yaml --task goal --json runs/play/goal_gpu.json
task: goal
episodes: 64
num_envs: 64
device: cuda
backend: warp
start: idle
