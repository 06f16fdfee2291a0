# Experiment: fine-tune the shipped causal GRU on the groups with real executions, with the
# summary read-out (losses/summary.py) beside InfoNCE. Control: the same with summary_weight 0.
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/gru_summary_ft
init_from: models/bite_r2r_7d_gru
encoder:
  arch: gru
  feature_set: 7d
epochs: 3
max_steps: 1500
groups_per_batch: 6
lr: 0.0003
weight_decay: 0.0001
schedule: cosine
warmup_steps: 50
tau: 0.07
seed: 1
length_buckets: 8
checkpoint_every: 100
summary_weight: 1.0
