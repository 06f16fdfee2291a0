# Issue 56, the robot projector: the shipped robot encoder's projector realigned with noisy
# executions in its pool (half of the R2R paths once more, executed by one of the robot
# encoder's training presets at 0.5-2x their noise, read from the measured poses, answered
# from the true poses). Stage 2 of 3: from stage 1 (configs/projector_smollm2_robot_s1.yaml).
#   bitnav align --config configs/projector_smollm2_robot_s2.yaml
checkpoint: models/bite_r2r_7d_cmd_robot
lm: smollm2
out: runs/align_robot_noisy
init_from: runs/align_robot/best
train_groups: data/r2r_train_groups_exec.parquet
queries: [q1, q2, net_turn, turn_count, distance, last_turn, home_direction, first_turn, farthest, revisit, turning_half]
query_weights: {q1: 3.0, q2: 3.0}
source_classes: [q1, q2]
aux_weight: 0.2
aux_heading: true
motion_noise: [act_2pct_0.5deg, act_5pct_1deg, act_5pct_2deg, act_10pct_3deg, locobot, harsh]
motion_noise_levels: [0.5, 2.0]
motion_noise_share: 0.5
steps: 400
lr: 5.0e-5
warmup_steps: 20
val_trajectories: 300
val_every: 200
checkpoint_every: 25
progress: false
