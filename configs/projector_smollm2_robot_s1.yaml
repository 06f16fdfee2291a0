# Issue 56, the robot projector, stage 1 of 3: the default pair's projector realigned to the
# robot encoder on lattice inputs (300 steps). Stage 2 (configs/projector_smollm2_robot_s2.yaml)
# adds noisy executions to the pool.
#   bitnav align --config configs/projector_smollm2_robot_s1.yaml
checkpoint: models/bite_r2r_7d_cmd_robot
lm: smollm2
out: runs/align_robot
init_from: models/projector_smollm2_route
train_groups: data/r2r_train_groups_exec.parquet
queries: [q1, q2, net_turn, turn_count, distance, last_turn, home_direction, first_turn, farthest, revisit, turning_half]
query_weights: {q1: 3.0, q2: 3.0}
source_classes: [q1, q2]
aux_weight: 0.2
aux_heading: true
steps: 300
lr: 5.0e-5
warmup_steps: 20
val_trajectories: 300
val_every: 150
checkpoint_every: 25
progress: false
