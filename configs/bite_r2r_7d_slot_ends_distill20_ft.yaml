# Lever tried in session 15 (weight 20; session 14 ran weight 1: its KL was 0.005-0.023 against InfoNCE ~2.6)
# Lever first tried in session 14 (issue 10, the Bi-GRU at threshold-20 / greedy-wr1.0): the Bi-GRU of
# models/bite_r2r_7d_slot_wide, widened to mean_ends pooling, fine-tuned with Eq. (15) plus the
# KL to the batch neighbourhoods of the causal GRU models/bite_r2r_7d_gru_wide
# (losses/distill.py), which is at 0.964 / 0.974 on those two settings against the Bi-GRU's
# 0.940 / 0.938. Same data as that GRU (configs/bite_r2r_7d_gru_slot_wide_ft.yaml).
#   bitnav train --config THIS   (600 steps)
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_slot_ends_distill20_ft
init_from: models/bite_r2r_7d_slot_wide
distill_from: models/bite_r2r_7d_gru_wide
distill_weight: 20.0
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
max_steps: 600
groups_per_batch: 12
lr: 0.0002
weight_decay: 0.0001
schedule: cosine
warmup_steps: 50
tau: 0.03
seed: 18
length_buckets: 8
checkpoint_every: 100
