# Lever tried in session 27 (issue 10): as configs/bite_r2r_7d_bigru_from_gru_ft.yaml, but the
# weights that read the backward direction start at their fresh init (backward_init 1.0), not
# at zero: in that run they grew to 2-3% of the forward columns' norm and z hardly read the
# backward direction (the cosine of z with and without it: 0.9999). lr 2e-4 as the GRU's run.
#   bitnav train --config THIS   (data: see configs/bite_r2r_7d_bigru_from_gru_ft.yaml)
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_bigru_from_gru_bw_ft
init_from: models/bite_r2r_7d_gru_wide
heading_grad: 0.2
backward_init: 1.0
summary_weight: 1.0
summary_targets: heading_class
encoder:
  arch: bigru
  feature_set: 7d
  pooling: mean_ends
  heading_dims: 24
  heading_hidden: 128
  heading_scale: 0.05
epochs: 10
max_steps: 1500
groups_per_batch: 12
lr: 0.0002
weight_decay: 0.0001
schedule: cosine
warmup_steps: 50
tau: 0.03
seed: 28
length_buckets: 8
checkpoint_every: 100
