# Lever tried in session 14 (issue 10): configs/bite_r2r_7d_gru_slot_wider_ft.yaml reached
# threshold-20 0.969 but its within-group Recall@9 fell to 0.989, because groups of 10 that hold
# 7.9 real executions keep only two augmented members. Here each group holds 14 trajectories
# (up to 8 real executions from the twelve follower settings, the rest augmented, so about six),
# i.e. more than the paper's 10, to keep both kinds of positive; the val_unseen groups are
# unchanged (10). 1,500 steps from the shipped models/bite_r2r_7d_gru_wide at the wider run's lr.
#   bitnav data build --split train --executions threshold-5 threshold-10 threshold-20 \
#     threshold-25 threshold-30 greedy-wr0.25 greedy-wr0.75 greedy-wr1.0 greedy-wr1.25 \
#     greedy-wr1.5 threshold-20-wr0.75 threshold-25-wr1.0 --max-executions 8 --variants 14 \
#     --out data/r2r_train_groups_exec_wider14.parquet
#   bitnav train --config THIS
data: data/r2r_train_groups_exec_wider14.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_slot_wider14_ft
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
tau: 0.03
seed: 16
length_buckets: 8
checkpoint_every: 100
