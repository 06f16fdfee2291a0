# Lever tried in session 11 (issue 10, the widest follower settings): the heading-slot encoder
# of configs/bite_r2r_7d_gru_slotgrad_ft.yaml, 3,000 more steps with 12 groups (120
# trajectories) a batch instead of 6, so each softmax holds twice the negatives.
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_slotg12_ft
init_from: runs/bite_r2r_7d_gru_slotgrad_ft/best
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
groups_per_batch: 12
lr: 0.0003
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.03
seed: 5
length_buckets: 8
checkpoint_every: 100
