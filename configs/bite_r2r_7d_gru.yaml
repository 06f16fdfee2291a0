# The causal (incremental-memory) encoder of session 3, mean pooling: 7-D one-way GRU on the
# R2R train groups with real follower executions. Replaced as the default by
# bite_r2r_7d_gru_meanlast.yaml + bite_r2r_7d_gru_meanlast_ft.yaml (docs/encoder.md, "Real executions"),
# validated on val_unseen. Build the data first:
#   bitnav data build --split train --executions --out data/r2r_train_groups_exec.parquet
#   bitnav data build --split val_unseen --out data/r2r_val_unseen_groups.parquet
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru
encoder:
  arch: gru
  feature_set: 7d
epochs: 16
groups_per_batch: 6
lr: 0.001
weight_decay: 0.0001
schedule: cosine
warmup_steps: 200
tau: 0.07
seed: 0
length_buckets: 8
checkpoint_every: 100
