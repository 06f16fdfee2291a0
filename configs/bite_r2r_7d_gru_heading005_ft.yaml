# Lever tried in session 10 (issue 10, probe Q1): as bite_r2r_7d_gru_heading_ft.yaml (the
# 24-way end-heading read-out of z beside InfoNCE, from the tau-0.03 candidate) at a tenth of
# the weight, 0.05, so that the heading takes a small part of z.
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_heading005_ft
init_from: models/bite_r2r_7d_gru_tau03
summary_weight: 0.05
summary_targets: heading_class
encoder:
  arch: gru
  feature_set: 7d
  pooling: mean_last
epochs: 6
groups_per_batch: 6
lr: 0.0003
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.03
seed: 8
length_buckets: 8
checkpoint_every: 100
