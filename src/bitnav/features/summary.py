"""The fixed summary vector: the honest baseline for what a learned memory adds.

Nine numbers that answer most end-of-path questions by construction: the dead-reckoned end
pose (c_x, c_y, sin theta, cos theta), the counts of forward, left and right actions, the
number of turns (maximal runs of same-direction turn actions) and the path length in metres.
Projected into the language model the same way as the encoder's output (``--setups
summary``), it tells which answers need the learned memory and which only need these counts.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .actions import FORWARD, TURN_LEFT, TURN_RIGHT, Kinematics, parse_actions, turn_runs
from .motion import end_pose

SUMMARY_COLUMNS = ("c_x", "c_y", "sin_theta", "cos_theta", "n_forward", "n_left", "n_right", "n_turns",
                   "path_m")
SUMMARY_DIM = len(SUMMARY_COLUMNS)


def summary_vectors(actions_list: Sequence, kin: Kinematics = Kinematics()) -> np.ndarray:
    """The summary of each trajectory, (N, 9) float32 in ``SUMMARY_COLUMNS`` order."""
    out = np.empty((len(actions_list), SUMMARY_DIM), dtype=np.float32)
    if len(actions_list) == 0:
        return out
    out[:, :4] = end_pose(actions_list, kin)
    for i, a in enumerate(actions_list):
        a = parse_actions(a)
        n_fwd = int((a == FORWARD).sum())
        out[i, 4:] = (n_fwd, int((a == TURN_LEFT).sum()), int((a == TURN_RIGHT).sum()), turn_runs(a),
                      n_fwd * kin.step_length)
    return out
