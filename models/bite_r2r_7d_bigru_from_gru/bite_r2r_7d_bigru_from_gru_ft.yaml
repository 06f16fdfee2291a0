# Lever tried in session 27 (issue 10, the Bi-GRU on real executions): a Bi-GRU that starts at
# the default causal GRU (models/bite_r2r_7d_gru_wide). Both directions take the GRU's weights,
# the columns that cross directions and the ones of W_1 / W_3 that read the backward parts of
# the mean_ends h-bar start at zero, so the run starts at the GRU's z (and its cross-source
# figures) and the backward direction enters as it trains. Data as the GRU's last run:
#   bitnav data build --split train --executions threshold-5 threshold-10 threshold-20 \
#     threshold-30 greedy-wr0.25 greedy-wr0.75 greedy-wr1.0 greedy-wr1.5 --max-executions 8 \
#     --out data/r2r_train_groups_exec_wide.parquet
#   bitnav train --config THIS
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_bigru_from_gru_ft
init_from: models/bite_r2r_7d_gru_wide
heading_grad: 0.2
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
lr: 0.0001
weight_decay: 0.0001
schedule: cosine
warmup_steps: 50
tau: 0.03
seed: 27
length_buckets: 8
checkpoint_every: 100
