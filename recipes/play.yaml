# Play the controller on the CPU with the shipped checkpoints (overrides PlayCfg's defaults).
#   python recipes/play.py --task goal --video runs/play/goal.mp4 --json runs/play/goal.json
# Every key of uniphys_rl.control.play.PlayCfg can be set here or as key.sub=value arguments,
# e.g. goal.controller.guidance.samples=3, text.prompts="walk:0,jog:150", obstacle.task.radius_m=0.3
task: goal
episodes: 1
num_envs: 1
device: cpu
backend: mujoco
start: idle
