# Lever for the Bi-GRU (issue 10, session 12): the first shipped Bi-GRU (models/bite_r2r_7d)
# fine-tuned on the groups with real executions at the causal GRU's best temperature, 0.03
# (its session-6 lever), instead of 0.07 as in configs/bite_r2r_7d_exec_finetune.yaml.
#   bitnav train --config THIS
# Build the data first:
#   bitnav data build --split train --executions --out data/r2r_train_groups_exec.parquet
#   bitnav data build --split val_unseen --out data/r2r_val_unseen_groups.parquet
data: data/r2r_train_groups_exec.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_tau03_exec_ft
init_from: models/bite_r2r_7d
encoder:
  arch: bigru
  feature_set: 7d
epochs: 6
groups_per_batch: 6
lr: 0.0003
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.03
seed: 0
length_buckets: 8
checkpoint_every: 100
