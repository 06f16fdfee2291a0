# Longer training, measured: 3,600 more steps of the mean+last GRU (configs/bite_r2r_7d_gru_meanlast.yaml)
# at a lower learning rate, same data and objective.
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_meanlast_ft
init_from: runs/bite_r2r_7d_gru_meanlast/best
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
tau: 0.07
seed: 1
length_buckets: 8
checkpoint_every: 100
