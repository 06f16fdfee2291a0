# The shipped BITE encoder (7-D Bi-GRU), fine-tuned on the R2R train groups with real follower
# executions (docs/encoder.md, "Real executions"), validated on val_unseen. It starts from
# the Bi-GRU first shipped with this project (16 epochs on augmented groups only, commit
# 6b9e7de, still shipped as models/bite_r2r_7d): bitnav train --config THIS --init-from models/bite_r2r_7d
# Build the data first:
#   bitnav data build --split train --executions --out data/r2r_train_groups_exec.parquet
#   bitnav data build --split val_unseen --out data/r2r_val_unseen_groups.parquet
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_exec
encoder:
  arch: bigru
  feature_set: 7d
epochs: 6
groups_per_batch: 6
lr: 0.0003
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.07
seed: 0
length_buckets: 8
checkpoint_every: 100
