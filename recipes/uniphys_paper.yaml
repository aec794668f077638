# The paper's behaviour model and schedule: a 12 x 768 decoder (96 M parameters), CLIP ViT-B/32
# text (512-d), batch 1024, AdamW 1.5e-4 with 10 k warm-up steps and a cosine decay, 15 k epochs
# of 32-token clips cut with stride 8 (the run length follows from the dataset's size).
#   torchrun --nproc-per-node 8 recipes/train_uniphys.py --recipe recipes/uniphys_paper.yaml \
#       --data runs/behavior_data_clip
# On one GPU: python recipes/train_uniphys.py --recipe recipes/uniphys_paper.yaml --data ...
data:
  root: runs/behavior_data
  text_encoder: clip
  clip_len: 32
  stride: 8
  num_workers: 8
model:
  width: 768
  depth: 12
  heads: 8
  ffn: 2048
  dropout: 0.1
  text_dim: 512
batch_size: 1024
steps: 0
epochs: 15000
optim:
  lr: 1.5e-4
  warmup_steps: 10000
ema:
  decay: 0.9999
precision: bf16
compile: true
eval:
  every: 20000
  hook: plan_stats
  best_metric: in_range_frac
log_every: 100
checkpoint_every: 5000
keep_every: 100000
out_dir: runs/uniphys_paper
