# Issue 56, the robot projector, stage 6 (session 44): stage 5 with the noisy executions whose true
# heading lies within half a turn of a Q1 edge drawn 3x within their class (boundary_from_poses),
# where stage 5 still answered the lattice's point classes.
#   bitnav align --config configs/projector_smollm2_robot_s6.yaml
checkpoint: runs/bite_r2r_7d_cmd_robot_s5/best
lm: smollm2
out: runs/align_robot_s6
init_from: runs/align_robot_s5/best
projector_input: pooled_slot
train_groups: data/r2r_train_groups_exec.parquet
queries: [q1, q2, net_turn, turn_count, distance, last_turn, home_direction, first_turn, farthest, revisit, turning_half]
query_weights: {q1: 4.0, q2: 2.0}
boundary_weights: {q1: 3.0}
boundary_from_poses: true
source_classes: [q1, q2]
aux_weight: 0.2
aux_heading: true
motion_noise: [act_2pct_0.5deg, act_5pct_1deg, act_5pct_2deg, act_10pct_3deg, locobot, harsh]
motion_noise_levels: [0.5, 2.0]
motion_noise_share: 1.0
steps: 500
lr: 2.0e-4
warmup_steps: 20
val_trajectories: 300
val_every: 500
checkpoint_every: 25
progress: false
