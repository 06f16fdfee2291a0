"""Step time of the answer loss with vocabulary logits at every position against the answer positions only
(forward + backward, 16 QA prompts, SmolLM2, bf16; run: .venv/bin/python tools/bench_answer_loss.py)."""
import time

import numpy as np

from bitnav.bridge.alignment import load_trajectory_lm
from bitnav.bridge.projector import TrajectoryProjector
from bitnav.bridge.prompts import user_text
from bitnav.data.procedural import random_trajectories
from bitnav.queries import QUERIES

tlm = load_trajectory_lm("models/bite_r2r_7d_gru", "smollm2", TrajectoryProjector.from_pretrained("models/projector_smollm2_gru"))
trajs = random_trajectories(16, 0, 15, 124)
qs = ["q1", "q2"]  # the two queries of Table I: an answer for every trajectory
prompts = [tlm.format_prompt(user_text("bite", QUERIES[qs[i % len(qs)]].question, actions=t))
           for i, t in enumerate(trajs)]
answers = [QUERIES[qs[i % len(qs)]].answer(t, tlm.encoder.kinematics)[0] for i, t in enumerate(trajs)]
x = tlm.encoder_inputs(trajs)
res = {False: [], True: []}
for rep in range(4):
    for lean in (False, True):
        tlm.projector.zero_grad()
        t0 = time.perf_counter()
        out = tlm.loss(prompts, answers, tlm.trajectory_vectors(encoder_inputs=x), autocast_bf16=True, answer_logits_only=lean)
        out["loss"].backward()
        res[lean].append(time.perf_counter() - t0)
for k, v in res.items():
    print("answer_logits_only", k, "median s", round(float(np.median(v[1:])), 3), [round(a, 3) for a in v])
