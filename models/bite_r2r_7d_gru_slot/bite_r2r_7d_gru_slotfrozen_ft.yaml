# Lever tried in session 11 (issue 10, probe Q1 without the real-execution cost): the
# tau-0.03 candidate with a heading slot in z. z = [sqrt(1 - s^2) u/|u|, s v/|v|], v of 24
# dimensions from h-bar through its own 128 units and a stop-gradient, s = 0.05, so cosine
# similarity sees the slot at weight s^2 = 0.0025. v/|v| is asked for the scores of the 24
# end-heading classes (cross-entropy of 16 v/|v|). Everything but the slot is frozen at
# models/bite_r2r_7d_gru_tau03, so u (and retrieval by it) is exactly that encoder's.
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_slotfrozen_ft
init_from: models/bite_r2r_7d_gru_tau03
freeze: [backbone, head.fc1, head.fc2]
summary_weight: 1.0
summary_targets: heading_class
encoder:
  arch: gru
  feature_set: 7d
  pooling: mean_last
  heading_dims: 24
  heading_hidden: 128
  heading_scale: 0.05
epochs: 6
groups_per_batch: 6
lr: 0.001
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.03
seed: 3
length_buckets: 8
checkpoint_every: 100
