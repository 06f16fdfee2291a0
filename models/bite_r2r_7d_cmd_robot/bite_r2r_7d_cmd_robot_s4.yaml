# Issue 56, the robot encoder, stage 4 of 4 (session 42; docs/robustness/README.md).
# Both channels as input (7d_cmd: the measured motion's 7-D features, then the commands' dead
# reckoning) and noisy executions in the batches: a share of each batch's trajectories is
# executed by one of the motion models below (noise scaled by U(levels)) and read from its
# measured poses, in its own group. locobot_lite is held out of the mix.
# Stage 1 from the shipped default at lr 3e-4 (the commands' input weights start at zero),
# stage 2 at lr 1e-4, stage 3 with noise up to twice the presets', stage 4 up to three times.
#   bitnav train --config configs/bite_r2r_7d_cmd_robot_s4.yaml
data: data/r2r_train_groups_exec_wide.parquet
val: data/r2r_val_unseen_groups.parquet
out: runs/bite_r2r_7d_cmd_robot_s4
init_from: runs/bite_r2r_7d_cmd_robot_s3/best
heading_grad: 0.2
summary_weight: 1.0
summary_targets: heading_class
route_weight: 0.03
route_sigma: 0.1
encoder:
  arch: gru
  feature_set: 7d_cmd
  pooling: mean_last
  heading_dims: 24
  heading_hidden: 128
  heading_scale: 0.05
epochs: 10
max_steps: 1200
groups_per_batch: 12
lr: 0.0001
weight_decay: 0.0001
schedule: cosine
warmup_steps: 50
tau: 0.03
hard_negative_ratio: 0.2
seed: 45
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
