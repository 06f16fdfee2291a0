# Lever tried in session 13 (issue 10, the ends of the follower range): the candidate
# models/bite_r2r_7d_gru_slot fine-tuned on groups whose real executions span a wider range of
# follower settings (turn thresholds 5-30 degrees, waypoint radii 0.25-1.5 m, up to 8 a group)
# than the six of data/r2r_train_groups_exec.parquet, since its two weakest cross-source
# settings (threshold-20, greedy-wr1.0) were the ends of that range. 12 groups a batch.
#   bitnav data build --split train --executions threshold-5 threshold-10 threshold-20 \
#     threshold-30 greedy-wr0.25 greedy-wr0.75 greedy-wr1.0 greedy-wr1.5 --max-executions 8 \
#     --out data/r2r_train_groups_exec_wide.parquet
#   bitnav train --config THIS
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_slot_wide_ft
init_from: models/bite_r2r_7d_gru_slot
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
max_steps: 3000
groups_per_batch: 12
lr: 0.0002
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.03
seed: 13
length_buckets: 8
checkpoint_every: 100
