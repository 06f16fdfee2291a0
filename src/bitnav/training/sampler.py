"""Group-aware batch sampler (Sec. III-B, Eq. 7-8).

Every batch holds ``groups_per_batch`` (B_G) whole groups, all of each group's
trajectories, so each anchor sees its whole group as positives and the other groups'
members as negatives. An epoch visits every group once, in an order drawn from
(seed, epoch). Under data parallelism each optimiser step consumes ``world_size`` such
batches and rank r takes the r-th of them, so ranks always draw disjoint groups.

``length_buckets > 1`` sorts the epoch's shuffled groups by mean length inside windows of
``length_buckets`` steps before cutting them into steps, and shuffles the steps of each
window, so that the groups of a batch have similar lengths (less padding) while the order
of batches stays random.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np


class GroupBatchSampler:
    def __init__(self, group_id: np.ndarray, groups_per_batch: int = 6, seed: int = 0,
                 shuffle: bool = True, rank: int = 0, world_size: int = 1,
                 lengths: np.ndarray | None = None, length_buckets: int = 1, drop_last: bool = True):
        """
        Args:
            group_id: (N,) group label of every trajectory.
            lengths: (N,) trajectory lengths, needed for ``length_buckets > 1``.
            drop_last: drop the final step if it cannot give every rank a full batch.
        """
        group_id = np.asarray(group_id)
        if groups_per_batch < 2:
            raise ValueError("groups_per_batch must be at least 2 (negatives come from other groups)")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.groups, inverse = np.unique(group_id, return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        counts = np.bincount(inverse)
        self.members = np.split(order, np.cumsum(counts)[:-1])  # trajectory indices per group
        self.mean_length = (np.array([lengths[m].mean() for m in self.members])
                            if lengths is not None else None)
        if length_buckets > 1 and lengths is None:
            raise ValueError("length_buckets needs lengths")
        self.B_G, self.seed, self.shuffle = groups_per_batch, seed, shuffle
        self.rank, self.world_size, self.length_buckets, self.drop_last = rank, world_size, length_buckets, drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    @property
    def steps_per_epoch(self) -> int:
        per_step = self.B_G * self.world_size
        n = len(self.members)
        return n // per_step if self.drop_last else -(-n // per_step)

    def __len__(self) -> int:
        return self.steps_per_epoch

    def group_order(self) -> np.ndarray:
        """Indices (into the sorted unique groups) in this epoch's order."""
        n = len(self.members)
        if not self.shuffle:
            return np.arange(n)
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(n)
        if self.length_buckets > 1 and self.mean_length is not None:
            per_step = self.B_G * self.world_size
            w = per_step * self.length_buckets
            chunks = []
            for s in range(0, n, w):
                c = order[s:s + w]
                c = c[np.argsort(self.mean_length[c], kind="stable")]  # similar lengths together
                blocks = [c[i:i + per_step] for i in range(0, len(c), per_step)]
                chunks += [blocks[i] for i in rng.permutation(len(blocks))]  # steps in random order
            order = np.concatenate(chunks)
        return order

    def batches(self) -> Iterator[np.ndarray]:
        """Trajectory indices of this rank's batch at each step of the epoch."""
        order = self.group_order()
        per_step = self.B_G * self.world_size
        for s in range(self.steps_per_epoch):
            step_groups = order[s * per_step:(s + 1) * per_step]
            mine = step_groups[self.rank * self.B_G:(self.rank + 1) * self.B_G]
            if len(mine) == 0:
                continue
            yield np.concatenate([self.members[g] for g in mine])

    def __iter__(self) -> Iterator[list[int]]:
        for b in self.batches():
            yield b.tolist()
