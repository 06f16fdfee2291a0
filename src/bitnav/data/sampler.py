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

``hard_negative_ratio > 0`` makes that share of the batches hard: a random anchor group
and the ``groups_per_batch - 1`` not yet used groups whose end poses (``end_poses``, the
mean over a group's members of (c_x, c_y, sin theta, cos theta)) are nearest to it, so the
negatives of such a batch end close to the positives. The other batches are drawn (and
length-bucketed) as before; every group is still used once an epoch.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np


class GroupBatchSampler:
    def __init__(self, group_id: np.ndarray, groups_per_batch: int = 6, seed: int = 0,
                 shuffle: bool = True, rank: int = 0, world_size: int = 1,
                 lengths: np.ndarray | None = None, length_buckets: int = 1, drop_last: bool = True,
                 end_poses: np.ndarray | None = None, hard_negative_ratio: float = 0.0):
        """
        Args:
            group_id: (N,) group label of every trajectory.
            lengths: (N,) trajectory lengths, needed for ``length_buckets > 1``.
            drop_last: drop the final step if it cannot give every rank a full batch.
            end_poses: (N, 4) end pose of every trajectory, needed for ``hard_negative_ratio > 0``.
            hard_negative_ratio: share of batches built around the nearest end poses, in [0, 1].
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
        if not 0.0 <= hard_negative_ratio <= 1.0:
            raise ValueError(f"hard_negative_ratio must lie in [0, 1], got {hard_negative_ratio}")
        if hard_negative_ratio > 0 and end_poses is None:
            raise ValueError("hard_negative_ratio > 0 needs end_poses")
        self.group_pose = (np.stack([np.asarray(end_poses, np.float64)[m].mean(0) for m in self.members])
                           if end_poses is not None else None)  # (G, 4)
        self.hard_negative_ratio = hard_negative_ratio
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
        hard = None
        if self.hard_negative_ratio > 0:
            hard, order = self._hard_steps(order, rng)
        if self.length_buckets > 1 and self.mean_length is not None:
            per_step = self.B_G * self.world_size
            w = per_step * self.length_buckets
            chunks = []
            for s in range(0, n, w):
                c = order[s:s + w]
                c = c[np.argsort(self.mean_length[c], kind="stable")]  # similar lengths together
                blocks = [c[i:i + per_step] for i in range(0, len(c), per_step)]
                chunks += [blocks[i] for i in rng.permutation(len(blocks))]  # steps in random order
            order = np.concatenate(chunks) if chunks else order
        if hard is not None:  # hard steps at random places among the random ones
            per_step = self.B_G * self.world_size
            full = len(order) // per_step * per_step
            steps = [order[i:i + per_step] for i in range(0, full, per_step)] + hard
            order = np.concatenate([steps[i] for i in rng.permutation(len(steps))] + [order[full:]])
        return order

    def _hard_steps(self, order: np.ndarray, rng: np.random.Generator) -> tuple[list[np.ndarray], np.ndarray]:
        """Split the epoch's groups into hard steps (anchor + nearest unused end poses per
        batch) and the groups left for random batches, in ``order``'s order."""
        per_step = self.B_G * self.world_size
        n_steps = len(order) // per_step
        n_hard = int(round(self.hard_negative_ratio * n_steps))
        used = np.zeros(len(order), dtype=bool)
        pose = self.group_pose
        steps = []
        anchors = iter(order)
        for _ in range(n_hard):
            step = []
            for _ in range(self.world_size):  # each rank's batch is hard on its own
                a = next(g for g in anchors if not used[g])
                d = np.linalg.norm(pose - pose[a], axis=1)  # (G,)
                d[used] = np.inf
                d[a] = -1.0
                batch = np.argsort(d, kind="stable")[:self.B_G]
                used[batch] = True
                step.append(batch)
            steps.append(np.concatenate(step))
        rest = order[~used[order]]
        return steps, rest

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
