"""Step the trajectory memory with each action and ask the language model about the path.

    .venv/bin/python examples/memory_loop.py [--encoder models/bite_r2r_7d_gru_route] [--projector models/projector_smollm2_route]

Uses SmolLM2-135M-Instruct on the CPU (``--lm qwen3-vl:PATH`` runs Qwen3-VL on a GPU
machine the same way).
"""

import argparse

from bitnav.bridge.alignment import TrajectoryLM
from bitnav.bridge.backends import load_language_model
from bitnav.bridge.projector import TrajectoryProjector
from bitnav.bridge.prompts import user_text
from bitnav.memory import TrajectoryMemory
from bitnav.models import TrajectoryEncoder
from bitnav.queries import QUERIES, answers

ap = argparse.ArgumentParser()
ap.add_argument("--encoder", default="models/bite_r2r_7d_gru_route")  # the default memory encoder
ap.add_argument("--projector", default="models/projector_smollm2_route")  # aligned to it
ap.add_argument("--lm", default="smollm2")
args = ap.parse_args()

encoder = TrajectoryEncoder.from_pretrained(args.encoder)
model = TrajectoryLM(encoder, TrajectoryProjector.from_pretrained(args.projector), load_language_model(args.lm))
memory = TrajectoryMemory(encoder)

path = ["forward"] * 6 + ["turn-left"] * 6 + ["forward"] * 8 + ["turn-left"] * 3 + ["forward"] * 4
question = QUERIES["q1"].question
for t, action in enumerate(path, 1):
    memory.step(action)  # one decision step
    if t % 9 == 0 or t == len(path):
        e_traj = model.projector(memory.embedding(model.projector.config.input)[None])  # (1, hidden)
        actions_so_far = [{"forward": 1, "turn-left": 2}[a] for a in path[:t]]
        prompt = model.format_prompt(user_text("bite", question, actions=actions_so_far))
        reply = model.generate([prompt], e_traj, autocast_bf16=True)[0]  # the precision of alignment
        truth = answers("q1", [actions_so_far])[0][0]
        print(f"step {t:3d}: model says {reply!r:<12} (truth: {truth})")
