# Lever tried in session 29 (issue 10, the default GRU's threshold-20 setting): the default
# causal GRU (models/bite_r2r_7d_gru_wide, trained at tau 0.03) fine-tuned at a lower
# temperature on its own data. Its misses are paths whose ends lie within about 0.3 m of
# another's (docs/encoder.md, "Resolution"); a lower tau weighs the nearest negatives of a
# batch more without building batches around near ends (hard-negative batches hurt, see the
# recipe grid). Everything else as the GRU's last run. Data:
#   bitnav data build --split train --executions threshold-5 threshold-10 threshold-20 \
#     threshold-30 greedy-wr0.25 greedy-wr0.75 greedy-wr1.0 greedy-wr1.5 --max-executions 8 \
#     --out data/r2r_train_groups_exec_wide.parquet
#   bitnav train --config THIS
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_wide_tau02_ft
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
tau: 0.02
seed: 29
length_buckets: 8
checkpoint_every: 100
