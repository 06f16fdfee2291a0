# Lever tried in session 11 (issue 10): the heading slot of configs/bite_r2r_7d_gru_slotfrozen_ft.yaml,
# with the rest of the encoder training again (InfoNCE at tau 0.03) and a fifth of the slot's
# gradient let through to h-bar (heading_grad 0.2), so that the memory keeps the end heading
# exactly while the retrieval head (W_1, W_2) is free to ignore it.
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_slotgrad_ft
init_from: runs/bite_r2r_7d_gru_slotfrozen_ft/best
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
epochs: 6
groups_per_batch: 6
lr: 0.0003
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.03
seed: 4
length_buckets: 8
checkpoint_every: 100
