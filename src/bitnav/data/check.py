"""How close the waypoint follower comes to the official actions of a split."""

from __future__ import annotations

import os

import numpy as np

from ..features.actions import FORWARD, TURN_LEFT, TURN_RIGHT
from .follower import FollowerConfig, end_position_uv, follow_episode
from .vlnce import group_by_path, habitat_to_planar, load_episodes, load_ground_truth


def edit_distance(a, b) -> int:
    """Levenshtein distance between two action sequences (unit costs)."""
    a, b = list(a), list(b)
    prev = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        cur = [i] + [0] * len(b)
        for j, y in enumerate(b, 1):
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (x != y))
        prev = cur
    return prev[-1]


def check_follower(root: str | os.PathLike | None, split: str = "val_unseen",
                   cfg: FollowerConfig = FollowerConfig(), limit: int | None = None) -> dict:
    """Compare follower actions with the official ones, one path at a time.

    Returns a dict of figures: ``median_length_ratio``, ``median_end_diff_m``,
    ``p90_end_diff_m``, ``normalized_edit_distance`` (median over paths of
    edit distance / gt length), ``turns_ratio`` (follower turn actions / gt turn
    actions, summed over paths), and their spreads.
    """
    episodes = load_episodes(root, split)
    gts = load_ground_truth(root, split)
    paths = list(group_by_path(episodes).values())[:limit]
    ratio, end_diff, ned, turns_f, turns_g, fwd_f, fwd_g = [], [], [], 0, 0, 0, 0
    for eps in paths:
        ep = eps[0]
        gt = gts.get(ep.episode_id)
        if gt is None:
            continue
        ours = follow_episode(ep, cfg)
        ratio.append(len(ours) / len(gt.actions))
        end_gt = habitat_to_planar(gt.locations[-1])
        end_diff.append(float(np.linalg.norm(end_position_uv(ep, ours) - end_gt)))
        ned.append(edit_distance(ours, gt.actions) / len(gt.actions))
        turns_f += int(np.isin(ours, (TURN_LEFT, TURN_RIGHT)).sum())
        turns_g += int(np.isin(gt.actions, (TURN_LEFT, TURN_RIGHT)).sum())
        fwd_f += int((ours == FORWARD).sum())
        fwd_g += int((gt.actions == FORWARD).sum())
    ratio, end_diff, ned = map(np.asarray, (ratio, end_diff, ned))
    return {
        "split": split,
        "paths": int(len(ratio)),
        "follower": cfg.to_dict(),
        "median_length_ratio": float(np.median(ratio)),
        "mean_length_ratio": float(ratio.mean()),
        "median_end_diff_m": float(np.median(end_diff)),
        "p90_end_diff_m": float(np.percentile(end_diff, 90)),
        "max_end_diff_m": float(end_diff.max()),
        "normalized_edit_distance": float(np.median(ned)),
        "mean_normalized_edit_distance": float(ned.mean()),
        "turns_ratio": turns_f / max(turns_g, 1),
        "forward_ratio": fwd_f / max(fwd_g, 1),
    }
