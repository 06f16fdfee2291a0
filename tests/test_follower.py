import math

import numpy as np

from bitnav.data.check import check_follower, edit_distance
from bitnav.data.follower import FollowerConfig, follow_waypoints
from bitnav.features import integrate_actions


def test_edit_distance_small_cases():
    assert edit_distance([1, 2, 3], [1, 2, 3]) == 0
    assert edit_distance([1, 2, 3], [1, 3]) == 1
    assert edit_distance([], [1, 1]) == 2
    assert edit_distance([2, 2, 1], [1, 2, 2]) == 2


def test_follower_reaches_every_waypoint_on_random_polylines():
    rng = np.random.default_rng(0)
    for policy in ("greedy", "threshold"):
        cfg = FollowerConfig(policy=policy)
        for _ in range(200):
            pts = np.cumsum(rng.uniform(-3, 3, size=(5, 2)), axis=0)
            th0 = rng.uniform(-math.pi, math.pi)
            a = follow_waypoints(pts[0], th0, pts, cfg)
            assert a[-1] == 0 and len(a) < cfg.max_steps
            c = integrate_actions(a).c[-1]
            rot = np.array([[math.cos(th0), -math.sin(th0)], [math.sin(th0), math.cos(th0)]])
            assert np.linalg.norm(pts[0] + rot @ c - pts[-1]) < cfg.goal_radius


def test_follower_matches_official_actions_on_val_unseen(vlnce_root):
    """The figures of the data issue for the straight-line baseline (10 deg, 0.5 m) are
    0.95 / 0.08 m / 0.21 m / 0.16 / 0.82; the default follower must match or beat each."""
    r = check_follower(vlnce_root, "val_unseen")
    assert r["paths"] == 613
    assert abs(r["median_length_ratio"] - 1) <= 0.05
    assert r["median_end_diff_m"] <= 0.08
    assert r["p90_end_diff_m"] <= 0.21
    assert r["normalized_edit_distance"] <= 0.16
    assert 0.82 <= r["turns_ratio"] <= 1.18
