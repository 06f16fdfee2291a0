"""The navigator's loop on a robot: an instruction in, one action out at every step, the memory stepped.

    .venv/bin/python examples/navigate.py --run runs/nav_bite [--instruction "..."]

``--run`` is a navigator trained with ``bitnav train-nav`` (its ``best/``). On the CPU the
navigator is blind (SmolLM2, no images): it knows its progress through the instruction only
from the memory token. Actions are executed here by dead reckoning in free space; on a robot,
``memory.step(pose=odometry)`` takes the measured pose instead.
"""

import argparse

import numpy as np
import torch

from bitnav.bridge.prompts import nav_user_text
from bitnav.data.navigation import NAV_ACTIONS, NAV_IDS
from bitnav.evaluation.navigation_run import load_navigator
from bitnav.features.actions import STOP
from bitnav.memory import TrajectoryMemory

ap = argparse.ArgumentParser()
ap.add_argument("--run", required=True, help="a train-nav run folder or saved navigator")
ap.add_argument("--instruction", default="Walk forward past the table, turn left at the hallway and stop at the door.")
ap.add_argument("--max-steps", type=int, default=120)
args = ap.parse_args()

model, cfg = load_navigator(args.run)
setup, source = cfg["setup"], model.projector.config.input
memory = TrajectoryMemory(model.encoder)
taken: list[int] = []
while len(taken) < args.max_steps:
    prompt = model.format_prompt(nav_user_text(setup, args.instruction, np.asarray(taken, dtype=np.int8)))
    if not taken:  # the empty memory reads as one step that moves nothing, as in training
        x = torch.from_numpy(model.encoder.embed_actions([[STOP]], output=source))
    else:
        x = memory.embedding(source)[None]
    scores = model.candidate_log_probs([prompt], model.projector(x), NAV_ACTIONS)[0]
    action = NAV_IDS[int(scores.argmax())]
    probs = torch.softmax(scores, 0)
    print(f"step {len(taken) + 1:3d}: {NAV_ACTIONS[int(scores.argmax())]:<10} "
          + " ".join(f"{a} {p:.2f}" for a, p in zip(NAV_ACTIONS, probs.tolist())))
    taken.append(action)
    if action == STOP:
        break
    memory.step(action)  # one decision step: the only memory update
