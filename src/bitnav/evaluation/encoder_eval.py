"""Evaluate a trajectory encoder on a group file: Recall@K, MAP@R and the test InfoNCE loss."""

from __future__ import annotations

import numpy as np
import torch

from ..data.groups import GroupTable
from ..errors import InputError
from ..features.motion import end_pose
from ..losses.infonce import multi_positive_infonce
from ..models.encoder import TrajectoryEncoder
from .retrieval import retrieval_metrics


def grouped_infonce(z: np.ndarray | torch.Tensor, group_id: np.ndarray, groups_per_batch: int = 6,
                    tau: float = 0.07) -> float:
    """Mean InfoNCE over consecutive batches of ``groups_per_batch`` whole groups (sorted by
    id), the test-loss protocol: the same batch shape as training, no shuffling."""
    z = torch.as_tensor(np.asarray(z, dtype=np.float32))
    y = torch.as_tensor(np.asarray(group_id)).long()
    groups = torch.unique(y)
    losses, weights = [], []
    for s in range(0, len(groups), groups_per_batch):
        sel = torch.isin(y, groups[s:s + groups_per_batch])
        if len(groups[s:s + groups_per_batch]) < 2:
            continue
        out = multi_positive_infonce(z[sel], y[sel], tau)
        losses.append(float(out["loss"]))
        weights.append(int(out["n_anchors"]))
    return float(np.average(losses, weights=weights)) if losses else float("nan")


def evaluate_encoder(model: TrajectoryEncoder, table: GroupTable, tau: float = 0.07,
                     groups_per_batch: int = 6, ks=(1, 5, 9), batch_size: int = 512) -> dict:
    """Embed every trajectory of ``table`` and report retrieval figures and the test loss."""
    if len(table) == 0:
        raise InputError("the evaluation pool is empty")
    z = model.embed_actions(table.actions, batch_size=batch_size)
    out = retrieval_metrics(z, table.group_id, ks)
    out["infonce"] = grouped_infonce(z, table.group_id, groups_per_batch, tau)
    return out


def end_pose_features(table: GroupTable) -> np.ndarray:
    """Dead-reckoned end pose (c_x, c_y, sin theta, cos theta) of every trajectory (N, 4)."""
    return end_pose(table.actions)


def end_pose_baseline(table: GroupTable, ks=(1, 5, 9)) -> dict:
    """Nearest neighbours by Euclidean distance on the end pose: groups are defined by
    their end pose, so this non-learned baseline is strong."""
    return retrieval_metrics(end_pose_features(table), table.group_id, ks, metric="euclidean")
