# Issue 58: the architecture x feature-set grid at the shipped default's recipe, each cell from
# scratch until validation Recall@9 has stopped rising. The shipped default's recipe: groups
# with follower executions (exec_wide), multi-positive InfoNCE at tau 0.03, a fifth of the
# batches built around near ends, 12 groups a batch, AdamW with a cosine schedule after a
# warm-up. Its GRU-only parts (mean_last pooling, the heading slot, the route teacher) are
# left out, so that every architecture trains the same objective on the same batches.
# Validation (all val_unseen groups, every epoch of 300 steps) also scores cross-source top-1
# on every follower setting of `bitnav eval cross-source`.
#   bitnav data build --split train --executions threshold-5 threshold-10 threshold-20 \
#     threshold-30 greedy-wr0.25 greedy-wr0.75 greedy-wr1.0 greedy-wr1.5 --max-executions 8 \
#     --out data/r2r_train_groups_exec_wide.parquet
#   bitnav data build --split val_unseen --out data/r2r_val_unseen_groups.parquet
#   bitnav ablate --config configs/ablation_converged.yaml --data data/r2r_train_groups_exec_wide.parquet \
#     --val data/r2r_val_unseen_groups.parquet --val-max-groups 0 --steps 15000 --seeds 0 \
#     --features 7d 5d --out runs/ablate_converged
groups_per_batch: 12
lr: 0.001
weight_decay: 0.0001
schedule: cosine
warmup_steps: 200
tau: 0.03
hard_negative_ratio: 0.2
length_buckets: 8
checkpoint_every: 100
keep_checkpoints: 1
patience: 3
val_cross_source: [greedy, threshold-10, threshold-20, greedy-wr1.0, threshold-15, greedy-wr0.4]
