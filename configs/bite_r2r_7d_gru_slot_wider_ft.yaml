# Lever tried in session 13 (issue 10, threshold-20 still under 0.97 after
# configs/bite_r2r_7d_gru_slot_wide_ft.yaml): 1,500 more steps from that run's best/ at a lower
# lr on groups whose executions come from twelve follower settings (thresholds 5-30 degrees,
# waypoint radii 0.25-1.5 m, two mixed), still at most 8 a group (7.9 on average) so that each
# group keeps two augmented members; threshold-15 and greedy-wr0.4 stay held out.
#   bitnav data build --split train --executions threshold-5 threshold-10 threshold-20 \
#     threshold-25 threshold-30 greedy-wr0.25 greedy-wr0.75 greedy-wr1.0 greedy-wr1.25 \
#     greedy-wr1.5 threshold-20-wr0.75 threshold-25-wr1.0 --max-executions 8 \
#     --out data/r2r_train_groups_exec_wider.parquet
#   bitnav train --config THIS
data: data/r2r_train_groups_exec_wider.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_slot_wider_ft
init_from: runs/bite_r2r_7d_gru_slot_wide_ft/best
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
seed: 15
length_buckets: 8
checkpoint_every: 100
