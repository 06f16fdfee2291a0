# Lever measured in session 6 (issue 10): the shipped default fine-tuned 3,600 more steps at a
# lower InfoNCE temperature (0.05 against 0.07); same data, batches and schedule otherwise.
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_tau05_ft
init_from: models/bite_r2r_7d_gru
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
tau: 0.05
seed: 2
length_buckets: 8
checkpoint_every: 100
