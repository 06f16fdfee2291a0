# Lever tried in session 31 (issue 10, the default GRU's threshold-20 setting): the default
# causal GRU (models/bite_r2r_7d_gru_wide) fine-tuned with a fifth of its batches built around
# the nearest end poses. Hard-negative batches hurt when training from scratch with half of
# the batches hard (the recipe grid, docs/encoder.md); its misses are ends within about 0.3 m of
# another path's, which random batches of 12 groups almost never hold. Everything else as the
# tau 0.02 fine-tune of session 29, at the default's own tau 0.03. Data:
#   bitnav data build --split train --executions threshold-5 threshold-10 threshold-20 \
#     threshold-30 greedy-wr0.25 greedy-wr0.75 greedy-wr1.0 greedy-wr1.5 --max-executions 8 \
#     --out data/r2r_train_groups_exec_wide.parquet
#   bitnav train --config THIS
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_wide_hard02_ft
init_from: models/bite_r2r_7d_gru_wide
heading_grad: 0.2
summary_weight: 1.0
summary_targets: heading_class
encoder:
  arch: gru
  feature_set: 7d
  pooling: mean_last
  heading_dims: 24
  heading_hidden: 128
  heading_scale: 0.05
epochs: 10
max_steps: 1500
groups_per_batch: 12
lr: 0.0001
weight_decay: 0.0001
schedule: cosine
warmup_steps: 50
tau: 0.03
hard_negative_ratio: 0.2
seed: 31
length_buckets: 8
checkpoint_every: 100
