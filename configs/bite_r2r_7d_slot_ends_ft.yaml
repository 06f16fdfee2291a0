# Lever tried in session 13 (issue 10, the Bi-GRU at threshold-20 / greedy-wr1.0): the Bi-GRU of
# models/bite_r2r_7d_slot_wide with pooling mean_ends (h-bar = [mean; the forward direction's
# last output; the backward direction's first], both of which have seen the whole path). W_1 and
# the slot's W_3 are widened with zero columns, so the run starts at that encoder's z.
#   bitnav train --config THIS   (data: see configs/bite_r2r_7d_gru_slot_wide_ft.yaml)
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_slot_ends_ft
init_from: models/bite_r2r_7d_slot_wide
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
max_steps: 1200
groups_per_batch: 12
lr: 0.0002
weight_decay: 0.0001
schedule: cosine
warmup_steps: 50
tau: 0.03
seed: 16
length_buckets: 8
checkpoint_every: 100
