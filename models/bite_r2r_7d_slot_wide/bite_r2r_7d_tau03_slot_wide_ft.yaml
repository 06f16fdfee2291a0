# Lever tried in session 13 (issue 10, the second shipped encoder): the Bi-GRU at tau 0.03
# (models/bite_r2r_7d_tau03) given the causal GRU's levers at once: the 24-D end-heading slot
# in z (new weights, the rest trainable, a fifth of the slot's gradient into h-bar), 12 groups a
# batch, and the wider follower range of data/r2r_train_groups_exec_wide.parquet (see
# configs/bite_r2r_7d_gru_slot_wide_ft.yaml for its build command).
#   bitnav train --config THIS
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_tau03_slot_wide_ft
init_from: models/bite_r2r_7d_tau03
heading_grad: 0.2
summary_weight: 1.0
summary_targets: heading_class
encoder:
  arch: bigru
  feature_set: 7d
  heading_dims: 24
  heading_hidden: 128
  heading_scale: 0.05
epochs: 10
max_steps: 2400
groups_per_batch: 12
lr: 0.0003
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.03
seed: 14
length_buckets: 8
checkpoint_every: 100
