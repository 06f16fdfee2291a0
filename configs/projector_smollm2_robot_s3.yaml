# Issue 56, the robot projector, stage 3 of 3 (shipped): every R2R path of the pool once more as a
# noisy execution, Q1's items one action from another answer drawn 3x within their class,
# Q1 asked more often. From stage 2 (configs/projector_smollm2_robot_s2.yaml).
#   bitnav align --config configs/projector_smollm2_robot_s3.yaml
checkpoint: models/bite_r2r_7d_cmd_robot
lm: smollm2
out: runs/align_robot_s3
init_from: runs/align_robot_noisy/best
train_groups: data/r2r_train_groups_exec.parquet
queries: [q1, q2, net_turn, turn_count, distance, last_turn, home_direction, first_turn, farthest, revisit, turning_half]
query_weights: {q1: 4.0, q2: 2.0}
boundary_weights: {q1: 3.0}
source_classes: [q1, q2]
aux_weight: 0.2
aux_heading: true
motion_noise: [act_2pct_0.5deg, act_5pct_1deg, act_5pct_2deg, act_10pct_3deg, locobot, harsh]
motion_noise_levels: [0.5, 2.0]
motion_noise_share: 1.0
steps: 300
lr: 5.0e-5
warmup_steps: 20
val_trajectories: 300
val_every: 300
checkpoint_every: 25
progress: false
