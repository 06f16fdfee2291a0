"""A robot's loop: step the memory with noisy measured poses and ask Q1 every few steps.

    .venv/bin/python examples/noisy_odometry.py [--model locobot] [--seed 0]

The commands are a real R2R path's follower actions when the data is there (else a fixed
path); `bitnav.data.robot` executes them with actuation noise and odometry error, the memory
reads what was sent and what odometry measured (`memory.step(action, pose=...)`), and the
truth comes from the true poses (`bitnav.queries.answer_from_poses`), beside what dead
reckoning of the odometry alone would answer. The default pair is the robot pair
(`SHIPPED["robot_projector"]`: the robot encoder, which reads both channels, and its projector).
"""

import argparse
from pathlib import Path

import numpy as np

from bitnav import TrajectoryLM
from bitnav.data.robot import PRESETS, execute
from bitnav.features.actions import ACTION_NAMES
from bitnav.models.api import shipped_model
from bitnav.queries import QUERIES, answer_from_poses

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--projector", default=str(shipped_model("robot_projector")),
                help="a projector folder (default: the robot pair's; models/projector_smollm2_route is the lattice pair)")
ap.add_argument("--model", default="locobot", choices=list(PRESETS), help="the motion model (default: PyRobot's LoCoBot)")
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--every", type=int, default=12, help="ask every N steps")
args = ap.parse_args()

try:  # a real path: the first val_unseen episode's follower commands
    from bitnav.data.follower import follow_episode
    from bitnav.data.vlnce import load_episodes

    commands = follow_episode(load_episodes(None, "val_unseen")[0])
    where = "val_unseen episode 1 (follower commands)"
except Exception:  # no data folder: a fixed path with turns both ways
    commands = np.array([1] * 8 + [2] * 6 + [1] * 10 + [3] * 9 + [1] * 6 + [2] * 3 + [1] * 4 + [0], np.int8)
    where = "a fixed path"
run = execute(commands, args.model, seed=args.seed)
planned = execute(commands, "exact").true_poses  # where the commands alone would have taken it
model = TrajectoryLM.from_pretrained(args.projector)
memory = model.memory()
memory.reset(start_pose=run.measured_poses[0])  # odometry's frame: the memory reads poses relative to it
question = QUERIES["q1"].question
print(f"{where}: {len(commands)} commands, motion model {args.model} (seed {args.seed}), "
      f"pair {Path(args.projector).name} ({model.encoder.config.feature_set} features)")
for t, (action, pose) in enumerate(zip(commands, run.measured_poses[1:]), 1):
    memory.step(int(action), pose=pose)  # what odometry reports after the command
    if t % args.every == 0 or t == len(commands):
        reply = model.ask(memory, question, last_action=int(action))
        truth = answer_from_poses("q1", commands[:t], run.true_poses[:t + 1])[1]
        odometry = answer_from_poses("q1", commands[:t], run.measured_poses[:t + 1])[0]
        drift = float(np.linalg.norm(run.measured_poses[t, :2] - run.true_poses[t, :2]))
        off = float(np.linalg.norm(run.true_poses[t, :2] - planned[t, :2]))
        print(f"step {t:3d} ({ACTION_NAMES[int(action)]:<10}) model says {reply!r:<9} truth {'/'.join(sorted(truth)):<11}"
              f" odometry alone {odometry:<7} odometry off by {drift:.2f} m, robot off the commands' path by {off:.2f} m")
