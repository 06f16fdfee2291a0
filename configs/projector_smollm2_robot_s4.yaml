# Issue 56, the robot projector, stage 4 (session 44): the encoder's stage 5, whose heading slot
# reads the measured heading (configs/bite_r2r_7d_cmd_robot_s5.yaml), and a projector that reads
# h-bar with the slot beside it (projector_input pooled_slot; the slot's columns of W_1 start
# at zero, so the run starts from stage 3's tokens). Stage 3's recipe, 400 steps at lr 1e-4.
#   bitnav align --config configs/projector_smollm2_robot_s4.yaml
checkpoint: runs/bite_r2r_7d_cmd_robot_s5/best
lm: smollm2
out: runs/align_robot_s4
init_from: runs/align_robot_s3/best  # stage 3 (in models/ until session 44: git checkout 6e912fa -- models/projector_smollm2_robot)
projector_input: pooled_slot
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
steps: 400
lr: 1.0e-4
warmup_steps: 20
val_trajectories: 300
val_every: 400
checkpoint_every: 25
progress: false
