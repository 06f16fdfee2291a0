# NOT RUN YET: prepared in session 14 and stopped after a few minutes to leave the CPU to the
# projector realignment (the GRU lever it copies, groups of 14, did not help the GRU).
# Lever tried in session 14 (issue 10, the Bi-GRU at threshold-20 / greedy-wr1.0): the mean_ends
# Bi-GRU of configs/bite_r2r_7d_slot_ends_ft.yaml (its last step, exported with
# tools/ship_encoder.py's export_step) continued for 1,200 steps on the groups of
# configs/bite_r2r_7d_gru_slot_wider14_ft.yaml: twelve follower settings, up to 8 real
# executions in groups of 14 (about six augmented members each).
#   bitnav train --config configs/bite_r2r_7d_slot_ends_ft.yaml    (first, if its run is gone)
#   bitnav train --config THIS
data: data/r2r_train_groups_exec_wider14.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_slot_ends_wider14_ft
init_from: runs/bite_r2r_7d_slot_ends_ft/step-1200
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
seed: 17
length_buckets: 8
checkpoint_every: 100
