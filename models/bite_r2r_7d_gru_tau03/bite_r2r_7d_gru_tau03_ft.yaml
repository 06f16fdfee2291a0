# Lever measured in session 6 (issue 10): a second 3,600 steps, from the tau-0.05 fine-tune
# (configs/bite_r2r_7d_gru_tau05_ft.yaml), at a temperature of 0.03.
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_tau03_ft
init_from: runs/bite_r2r_7d_gru_tau05_ft/best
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
seed: 3
length_buckets: 8
checkpoint_every: 100
