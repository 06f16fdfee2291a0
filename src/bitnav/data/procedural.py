"""Trajectories without a data set: R2R-like paths, and the paper's evaluation set (Sec. IV-C).

:func:`r2r_like_sources` draws random waypoint polylines (4 to 7 waypoints, legs of 1 to
3.5 m, turns between legs drawn around +-60 degrees) from a random start heading and runs
the waypoint follower through them, so the actions come out with R2R-like length and mix
(docs/data.md gives the measured statistics).

:func:`evaluation_trajectories` is the protocol of Sec. IV-C: for every length from 20 to
124, 10 trajectories whose steps are drawn independently from forward, turn-left and
turn-right, with equal probability by default (``probs``), with a fixed seed. They carry
no STOP. :func:`random_trajectories` draws such paths with random lengths.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..features.actions import FORWARD, TURN_LEFT, TURN_RIGHT
from .follower import FollowerConfig, follow_waypoints
from .groups import SourcePath

ALPHABET = np.array([FORWARD, TURN_LEFT, TURN_RIGHT], dtype=np.int8)


@dataclass(frozen=True)
class ProceduralConfig:
    min_waypoints: int = 4
    max_waypoints: int = 7
    min_leg_m: float = 1.0
    max_leg_m: float = 3.5
    turn_std_deg: float = 60.0

    def to_dict(self) -> dict:
        return asdict(self)


def r2r_like_sources(n: int, seed: int = 0, cfg: ProceduralConfig = ProceduralConfig(),
                     follower: FollowerConfig = FollowerConfig()) -> list[SourcePath]:
    """``n`` procedural source paths; path i depends only on (seed, i)."""
    if n <= 0:
        raise InputError(f"the number of procedural paths must be positive, got {n}")
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, i, 7])
        k = int(rng.integers(cfg.min_waypoints, cfg.max_waypoints + 1))
        heading = rng.uniform(-np.pi, np.pi)
        pts = [np.zeros(2)]
        for _ in range(k - 1):
            heading += np.radians(rng.normal(0.0, cfg.turn_std_deg))
            leg = rng.uniform(cfg.min_leg_m, cfg.max_leg_m)
            pts.append(pts[-1] + leg * np.array([np.cos(heading), np.sin(heading)]))
        start_theta = float(rng.uniform(-np.pi, np.pi))
        actions = follow_waypoints(pts[0], start_theta, np.stack(pts), follower)
        out.append(SourcePath(source_id=f"proc-{seed}-{i}", actions=actions, scene_id="procedural"))
    return out


def _action_probs(probs) -> np.ndarray | None:
    if probs is None:
        return None
    p = np.asarray(probs, dtype=np.float64)
    if p.shape != (3,) or not np.isfinite(p).all() or (p < 0).any() or p.sum() <= 0:
        raise InputError(f"probs must be three non-negative numbers (forward, left, right) with a positive sum, "
                         f"got {list(probs)}")
    return p / p.sum()


def random_trajectories(n: int, seed: int | Sequence[int], min_length: int = 20, max_length: int = 124,
                        probs=None) -> list[np.ndarray]:
    """The one generator of random paths: ``n`` trajectories of independent steps.

    Lengths are drawn uniformly from [min_length, max_length] (a single draw-free length
    when the two are equal), each step from forward, turn-left, turn-right with ``probs``
    (uniform by default). No STOP. Used by the probes, the alignment pool, the QA token
    counts and the benchmarks.

    Returns:
        list of int8 action arrays.
    """
    if n < 0 or not 1 <= min_length <= max_length:
        raise InputError(f"need n >= 0 and 1 <= min_length <= max_length, got {n}, {min_length}, {max_length}")
    rng = np.random.default_rng(seed)
    p = _action_probs(probs)
    lengths = [min_length] * n if min_length == max_length else rng.integers(min_length, max_length + 1, size=n)
    return [rng.choice(ALPHABET, size=int(L), p=p) for L in lengths]


def evaluation_trajectories(min_length: int = 20, max_length: int = 124, per_length: int = 10,
                            seed: int = 0, probs=(1 / 3, 1 / 3, 1 / 3)) -> list[np.ndarray]:
    """The Sec. IV-C evaluation set: ``per_length`` random trajectories of each length.

    Args:
        probs: probabilities of forward, turn-left, turn-right.
    Returns:
        list of int8 action arrays, ordered by length, (max-min+1)*per_length of them.
    """
    p = _action_probs(probs)
    if not 1 <= min_length <= max_length:
        raise InputError(f"need 1 <= min_length <= max_length, got {min_length}, {max_length}")
    rng = np.random.default_rng(seed)
    return [rng.choice(ALPHABET, size=length, p=p)
            for length in range(min_length, max_length + 1) for _ in range(per_length)]
