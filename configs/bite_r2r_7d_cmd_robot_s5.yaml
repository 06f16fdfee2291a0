# Issue 56, the robot encoder, stage 5 (session 44; docs/robustness/README.md).
# The heading slot reads the last feature row's measured heading (sin, cos) instead of h-bar
# (encoder option slot_input: heading): the recurrence carried the heading to ~3 deg (median),
# too coarse within a few degrees of Q1's +-7.5 deg edges. Everything but the slot (W_3, W_4,
# fresh) is frozen from stage 4, so the rest of z, and retrieval through it, is stage 4's.
# The slot learns the 24 heading classes of noisy executions' measured headings.
#   bitnav train --config configs/bite_r2r_7d_cmd_robot_s5.yaml
data: data/r2r_train_groups_exec_wide.parquet
out: runs/bite_r2r_7d_cmd_robot_s5
init_from: runs/bite_r2r_7d_cmd_robot_s4/best  # stage 4 (in models/ until session 44: git checkout 6e912fa -- models/bite_r2r_7d_cmd_robot)
freeze: [backbone, head.fc1, head.fc2]
summary_weight: 1.0
summary_targets: heading_class
encoder:
  arch: gru
  feature_set: 7d_cmd
  pooling: mean_last
  heading_dims: 24
  heading_hidden: 128
  heading_scale: 0.05
  slot_input: heading
epochs: 10
max_steps: 1500
groups_per_batch: 32
lr: 0.003
weight_decay: 0.0
schedule: cosine
warmup_steps: 50
tau: 0.03
seed: 46
length_buckets: 8
checkpoint_every: 100
motion_noise:
- act_2pct_0.5deg
- act_5pct_1deg
- act_5pct_2deg
- act_10pct_3deg
- locobot
- harsh
motion_noise_levels:
- 0.5
- 3.0
motion_noise_share: 0.5
motion_noise_add: false
