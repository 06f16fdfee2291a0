"""Independent, explicit-loop references used by the tests (deliberately naive)."""

import math

import numpy as np


def motion_features_loop(actions, d=0.25, alpha_deg=15.0):
    """Eq. (3)-(6) step by step: 7-D [c_x, c_y, sin, cos, d_theta, f_fwd, f_turn]."""
    alpha = math.radians(alpha_deg)
    cx = cy = theta = 0.0
    rows = []
    for a in actions:
        dth = alpha if a == 2 else (-alpha if a == 3 else 0.0)
        theta += dth
        if a == 1:
            cx += d * math.cos(theta)
            cy += d * math.sin(theta)
        rows.append([cx, cy, math.sin(theta), math.cos(theta), dth, float(a == 1), float(a in (2, 3))])
    return np.array(rows)
