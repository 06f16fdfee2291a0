# Lever tried in session 10 (issue 10, probe Q1): 3,600 more steps from the tau-0.03
# candidate (models/bite_r2r_7d_gru_tau03) on groups whose real executions end facing the
# way their source ends (`bitnav data build --split train --executions --same-end-heading
# --out data/r2r_train_groups_exec_heading.parquet`), plain InfoNCE at tau 0.03.
data: data/r2r_train_groups_exec_heading.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_gru_samehead_ft
init_from: models/bite_r2r_7d_gru_tau03
encoder:
  arch: gru
  feature_set: 7d
  pooling: mean_last
epochs: 6
groups_per_batch: 6
lr: 0.0003
weight_decay: 0.0001
schedule: cosine
warmup_steps: 100
tau: 0.03
seed: 6
length_buckets: 8
checkpoint_every: 100
