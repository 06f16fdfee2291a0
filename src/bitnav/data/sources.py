"""Source trajectories that seed the groups: VLN-CE paths (gt or follower) or procedural ones."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from ..errors import InputError
from .follower import FollowerConfig, follow_episode, follower_executions, parse_policy
from .groups import SourcePath
from .vlnce import group_by_path, load_episodes, load_ground_truth, split_files

SOURCES = ("auto", "gt", "reference")


def vlnce_sources(root: str | os.PathLike | None, split: str, source: str = "auto",
                  follower: FollowerConfig = FollowerConfig(), role: str = "guide",
                  progress: bool = True, executions: Sequence[str] = (), max_executions: int = 6,
                  max_execution_ratio: float = 1.3, same_end_heading: bool = False
                  ) -> tuple[list[SourcePath], str, dict]:
    """One source trajectory per path (``trajectory_id``) of a split.

    Args:
        source: ``gt`` uses the official actions (the split must have a gt file),
            ``reference`` runs the waypoint follower on the reference path (every split),
            ``auto`` picks ``gt`` where a gt file exists and ``reference`` otherwise.
        executions: follower settings (:func:`~bitnav.data.follower.parse_policy` names) whose
            distinct executions of each path join its group as real positives, at most
            ``max_executions`` of them, none longer than ``max_execution_ratio`` times the source.
        same_end_heading: each execution ends turned to face the way the source ends
            (:func:`~bitnav.data.follower.align_end_heading`).
    Returns:
        ``(sources, source_used, inputs)`` where ``inputs`` describes the files read.
    """
    for spec in executions:
        parse_policy(spec)  # an unknown name fails before any work
    if source not in SOURCES:
        raise InputError(f"unknown --source {source!r} (choose from {', '.join(SOURCES)})")
    ep_file, gt_file, fmt = split_files(root, split, role)
    if source == "auto":
        source = "gt" if gt_file.exists() else "reference"
    episodes = load_episodes(root, split, role)
    gts = load_ground_truth(root, split, role) if source == "gt" else {}
    out = []
    for tid, eps in tqdm(group_by_path(episodes).items(), desc=f"{split} paths ({source})", unit="path",
                         disable=not progress):
        ep = eps[0]
        if source == "gt":
            gt = gts.get(ep.episode_id)
            if gt is None:
                raise InputError(f"{gt_file}: episode {ep.episode_id}: no ground-truth record")
            actions = gt.actions
        else:
            actions = follow_episode(ep, follower)
        actions = np.asarray(actions, np.int8)
        real = (follower_executions(ep, executions, actions, max_execution_ratio, max_executions, same_end_heading)
                if executions else [])
        out.append(SourcePath(source_id=tid, actions=actions, scene_id=ep.scene_id, executions=real))
    inputs = {"format": fmt, "episodes_file": str(ep_file), "episodes": len(episodes),
              "paths": len(out), "gt_file": str(gt_file) if source == "gt" else None}
    return out, source, inputs
