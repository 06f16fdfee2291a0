# The causal (incremental-memory) encoder with mean+last pooling: h-bar is the masked mean of
# Eq. (10) and the output at the last step beside it (EncoderConfig.pooling). A causal GRU's
# mean weights the start as much as the end, and only its last output has seen the whole
# path. Same data and recipe as bite_r2r_7d_gru.yaml otherwise. Build the data first:
#   bitnav data build --split train --executions --out data/r2r_train_groups_exec.parquet
#   bitnav data build --split val_unseen --out data/r2r_val_unseen_groups.parquet
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_meanlast
encoder:
  arch: gru
  feature_set: 7d
  pooling: mean_last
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
