# The shipped default behaviour model: the 6 x 256 decoder (6.7 M parameters, 13.4 MB in fp16)
# reading MiniLM sentence embeddings (384-d), on the clips written by the dataset builder.
#   python recipes/train_uniphys.py --data runs/behavior_data [--device cuda] [--export OUT.pt]
#   torchrun --nproc-per-node 4 recipes/train_uniphys.py --data runs/behavior_data
# The defaults (UniPhysTrainCfg) are the paper's optimiser settings; this recipe shortens the run.
data:
  root: runs/behavior_data
  text_encoder: minilm
  num_workers: 4
batch_size: 1024
steps: 60000
optim:
  lr: 3.0e-4
  warmup_steps: 2000
ema:
  decay: 0.999
eval:
  every: 5000
  hook: plan_stats
  best_metric: in_range_frac
log_every: 50
checkpoint_every: 2000
keep_every: 20000
out_dir: runs/uniphys
