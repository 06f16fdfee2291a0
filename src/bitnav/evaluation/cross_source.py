"""Cross-source retrieval: real, independent executions of a path against its official actions.

Within-group retrieval (:mod:`.retrieval`) scores the encoder on our own augmentations. Here
the queries are executions of each path of a split by the waypoint follower under one
setting (:func:`~bitnav.data.follower.parse_policy`), and the gallery is the official (gt)
actions of every path of the split. A query is right when its own path's gt is the nearest
gallery item. Each follower setting is a query set of its own; the geometric baselines
(nearest neighbour on the dead-reckoned end pose, and on the path resampled by arc length)
are scored on the same queries.

Metrics per query set, over Q queries with one relevant gallery item each: ``top1``,
``top5``, ``mean_rank`` (1 is best) and ``map`` (mean average precision, which with one
relevant item is the mean reciprocal rank).
"""

from __future__ import annotations

import logging
import os
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..data.follower import CROSS_SOURCE_POLICIES, follow_episode, parse_policy
from ..data.vlnce import group_by_path, load_episodes, load_ground_truth, split_files
from ..errors import InputError
from ..features.motion import end_pose, resampled_path
from ..models.encoder import TrajectoryEncoder

log = logging.getLogger(__name__)
OUTPUTS = ("z", "hidden", "pooled")


def rank_metrics(query: np.ndarray, gallery: np.ndarray, target: np.ndarray, metric: str = "cosine",
                 ks=(1, 5)) -> dict:
    """Rank of each query's target in the gallery.

    Args:
        query: (Q, D) embeddings; gallery: (G, D); target: (Q,) index of the right gallery item.
        metric: ``cosine`` (rows L2-normalised here) or ``euclidean``.
    Returns:
        ``top{k}``, ``mean_rank``, ``median_rank``, ``map`` and the per-query ``ranks``.
    """
    q = torch.as_tensor(np.asarray(query, dtype=np.float32))
    g = torch.as_tensor(np.asarray(gallery, dtype=np.float32))
    if len(g) == 0:
        raise InputError("the gallery is empty")
    if len(q) == 0:
        raise InputError("no queries")
    if metric == "cosine":
        sim = torch.nn.functional.normalize(q, dim=1) @ torch.nn.functional.normalize(g, dim=1).T  # (Q, G)
    elif metric == "euclidean":
        sim = -torch.cdist(q.double(), g.double())  # (Q, G)
    else:
        raise ValueError(f"unknown metric {metric!r}")
    t = torch.as_tensor(np.asarray(target)).long()
    own = sim[torch.arange(len(q)), t]  # (Q,)
    ranks = 1 + (sim > own[:, None]).sum(1)  # ties count in the query's favour
    out = {f"top{k}": float((ranks <= k).float().mean()) for k in ks}
    out.update(mean_rank=float(ranks.float().mean()), median_rank=float(ranks.float().median()),
               map=float((1.0 / ranks.float()).mean()), ranks=ranks.tolist())
    return out


def real_executions(root: str | os.PathLike | None, split: str, policies: Sequence[str],
                    progress: bool = True, max_paths: int | None = None) -> dict:
    """The split's gt actions per path and each follower setting's execution of every path.

    Returns:
        ``{"path_ids": [...], "gt": [actions], "queries": {policy: [actions]}}``, paths in file order.
    """
    configs = {p: parse_policy(p) for p in policies}  # unknown names fail before any work
    if not configs:
        raise InputError("no follower policy given")
    _, gt_file, _ = split_files(root, split, "guide")
    if not gt_file.exists():
        raise InputError(f"{gt_file}: split {split!r} has no ground-truth actions; the cross-source "
                         "benchmark needs them (val_unseen has them)")
    episodes = load_episodes(root, split)
    gts = load_ground_truth(root, split)
    paths = list(group_by_path(episodes).items())[:max_paths]
    if not paths:
        raise InputError(f"split {split!r}: no paths, so the gallery would be empty")
    ids, gallery, queries = [], [], {p: [] for p in configs}
    for tid, eps in tqdm(paths, desc=f"{split} executions", unit="path", disable=not progress):
        ep = eps[0]
        gt = gts.get(ep.episode_id)
        if gt is None:
            raise InputError(f"{gt_file}: episode {ep.episode_id}: no ground-truth record")
        ids.append(tid)
        gallery.append(np.asarray(gt.actions, np.int8))
        for p, cfg in configs.items():
            queries[p].append(follow_episode(ep, cfg))
    return {"path_ids": ids, "gt": gallery, "queries": queries}


def cross_source_benchmark(encoders: dict[str, TrajectoryEncoder], executions: dict,
                           outputs: Sequence[str] = OUTPUTS) -> dict:
    """Score encoders and the geometric baselines on every query set of ``executions``.

    Args:
        encoders: name -> encoder.
        executions: from :func:`real_executions`.
    Returns:
        ``{"paths", "policies": {policy: {"<encoder>/<output>": metrics, "end_pose": ..,
        "resampled_path": .., "execution": stats}}}``; per-query ranks are kept in
        ``ranks`` for each row.
    """
    for o in outputs:
        if o not in OUTPUTS:
            raise InputError(f"unknown encoder output {o!r} (choose from {', '.join(OUTPUTS)})")
    gallery = executions["gt"]
    target = np.arange(len(gallery))
    g_pose, g_path = end_pose(gallery), resampled_path(gallery)
    g_emb = {(n, o): m.embed_actions(gallery, output=o) for n, m in encoders.items() for o in outputs}
    result = {"paths": len(gallery), "policies": {}}
    for policy, qs in executions["queries"].items():
        row = {}
        for (name, o), g in g_emb.items():
            row[f"{name}/{o}"] = rank_metrics(encoders[name].embed_actions(qs, output=o), g, target)
        row["end_pose"] = rank_metrics(end_pose(qs), g_pose, target, "euclidean")
        row["resampled_path"] = rank_metrics(resampled_path(qs), g_path, target, "euclidean")
        q_len = np.array([len(a) for a in qs], np.float64)
        g_len = np.array([len(a) for a in gallery], np.float64)
        end_err = np.linalg.norm(end_pose(qs)[:, :2] - g_pose[:, :2], axis=1)
        row["execution"] = {"identical_to_gt": float(np.mean([np.array_equal(a, b) for a, b in zip(qs, gallery)])),
                            "median_length_ratio": float(np.median(q_len / g_len)),
                            "median_end_diff_m": float(np.median(end_err)),
                            "p90_end_diff_m": float(np.percentile(end_err, 90))}
        result["policies"][policy] = row
    return result


def summary_rows(result: dict, metric: str = "top1") -> list[tuple[str, dict[str, float]]]:
    """(policy, {method: metric}) rows for a table."""
    return [(p, {k: v[metric] for k, v in row.items() if k != "execution"})
            for p, row in result["policies"].items()]


DEFAULT_POLICIES = CROSS_SOURCE_POLICIES
