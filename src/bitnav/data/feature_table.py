"""Motion features of a group file, computed once and sliced into padded batches."""

from __future__ import annotations

import numpy as np
import torch

from ..errors import InputError
from ..features.actions import Kinematics
from ..features.motion import motion_features_ragged
from .groups import GroupTable, read_groups


class FeatureTable:
    """All trajectories of a group file as one flat feature array plus offsets."""

    def __init__(self, table: GroupTable, feature_set: str, kin: Kinematics = Kinematics(),
                 max_groups: int | None = None):
        if max_groups is not None:
            keep = np.flatnonzero(np.isin(table.group_id, np.unique(table.group_id)[:max_groups]))
            table = table.subset(keep)
        self.table = table
        self.group_id = table.group_id
        self.flat, self.offsets = motion_features_ragged(table.actions, feature_set, kin)  # (sum T, F)
        self.lengths = np.diff(self.offsets)
        self.feature_set = feature_set

    @classmethod
    def from_file(cls, path, feature_set: str, kin: Kinematics = Kinematics(), max_groups=None) -> "FeatureTable":
        table = read_groups(path)
        sizes = np.bincount(np.unique(table.group_id, return_inverse=True)[1])
        if sizes.min() < 2:
            raise InputError(f"{path}: group {int(np.unique(table.group_id)[np.argmin(sizes)])} has a single "
                             "trajectory; contrastive training needs at least 2 per group")
        return cls(table, feature_set, kin, max_groups)

    def __len__(self) -> int:
        return len(self.lengths)

    def batch(self, idx) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Padded features (B, T_max, F), lengths (B,), group ids (B,) for rows ``idx``."""
        idx = np.asarray(idx, dtype=np.int64)
        lengths = self.lengths[idx]
        T = int(lengths.max())
        rows = np.concatenate([np.arange(self.offsets[i], self.offsets[i + 1]) for i in idx])
        x = np.zeros((len(idx), T, self.flat.shape[1]), dtype=np.float32)
        mask = np.arange(T)[None, :] < lengths[:, None]  # (B, T)
        x[mask] = self.flat[rows]
        return torch.from_numpy(x), torch.from_numpy(lengths), torch.from_numpy(self.group_id[idx])
