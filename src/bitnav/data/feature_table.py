"""Motion features of a group file, computed once and sliced into padded batches."""

from __future__ import annotations

import numpy as np
import torch

from ..errors import InputError
from ..features.actions import Kinematics
from ..features.motion import motion_features_ragged
from .groups import GroupTable, read_groups
from .robot import NoisyExecutions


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
        self.kin = kin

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

    def batch(self, idx, noise: NoisyExecutions | None = None, share: float = 0.0, add: bool = False,
              seed=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Padded features (B, T_max, F), lengths (B,), group ids (B,) for rows ``idx``.

        With ``noise``, a ``share`` of the rows (drawn from ``numpy.random.default_rng(seed)``)
        are executed by its motion models and read from their measured poses: in place of
        the lattice rows, or, with ``add``, as extra members of the same groups after them."""
        idx = np.asarray(idx, dtype=np.int64)
        if noise is not None and share > 0:
            return self._noisy_batch(idx, noise, share, add, seed)
        lengths = self.lengths[idx]
        T = int(lengths.max())
        rows = np.concatenate([np.arange(self.offsets[i], self.offsets[i + 1]) for i in idx])
        x = np.zeros((len(idx), T, self.flat.shape[1]), dtype=np.float32)
        mask = np.arange(T)[None, :] < lengths[:, None]  # (B, T)
        x[mask] = self.flat[rows]
        return torch.from_numpy(x), torch.from_numpy(lengths), torch.from_numpy(self.group_id[idx])

    def _noisy_batch(self, idx: np.ndarray, noise: NoisyExecutions, share: float, add: bool, seed):
        rng = np.random.default_rng(seed)
        picked = np.flatnonzero(rng.random(len(idx)) < share)
        feats = [self.flat[self.offsets[i]:self.offsets[i + 1]] for i in idx]
        noisy = [noise.features(self.table.actions[idx[j]], rng, self.feature_set, self.kin) for j in picked]
        groups = self.group_id[idx]
        if add:
            feats, groups = feats + noisy, np.concatenate([groups, groups[picked]])
        else:
            for j, f in zip(picked, noisy):
                feats[j] = f
        lengths = np.fromiter((len(f) for f in feats), np.int64, len(feats))
        x = np.zeros((len(feats), int(lengths.max()), self.flat.shape[1]), dtype=np.float32)
        for j, f in enumerate(feats):
            x[j, :len(f)] = f
        return torch.from_numpy(x), torch.from_numpy(lengths), torch.from_numpy(groups)
