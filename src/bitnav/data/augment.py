"""Endpoint-preserving augmentation: one source path becomes a group of variants (Sec. III-B).

On the ideal lattice a trajectory is a sequence of forward steps, each a vector of length
d along one of the N lattice headings (N = 360 / turn angle: 24 at 15 degrees), with turns in between. Its end position is the
sum of those vectors, so any operator that keeps the multiset of step vectors (or swaps
some for others with the same sum) keeps the end position exactly, and re-aiming to the
original final heading after the last step keeps the end heading.

Operators (each returns a new action list or ``None`` where it does not apply):

- ``swap_runs``   -- exchange two straight runs (vector addition commutes);
- ``move_chunk``  -- cut part of a straight run and reinsert it between two other runs;
- ``zigzag``      -- replace ``a`` steps along h by ``a`` steps at h+60 deg then ``a`` at
  h-60 deg (2 cos 60 deg = 1), a detour that returns to the line (only where 60 degrees is
  a whole number of turns);
- ``look_around`` -- insert a turn pair (j left then j right, or the reverse), j <= 3;
- ``flip_turn``   -- replace a k-step turn by the (N-k)-step turn the other way, only
  where that adds at most ``max_flip_extra`` actions (so mostly U-turns).

Turns between runs are rebuilt as the shortest rotation (a U-turn goes either way at
random). Variants are capped in length (``max_length_ratio`` of the source, at least
``min_extra`` more actions, and ``max_length`` in all), must differ from the source and from each other, and candidates are
drawn until the group is full. Variant 0 of a group is always the source, unchanged.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from ..configs import check_float, check_int, check_type
from ..errors import InputError
from ..features.actions import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, Kinematics, parse_actions

OPERATORS = ("swap_runs", "move_chunk", "zigzag", "look_around", "flip_turn")


@dataclass(frozen=True)
class AugmentConfig:
    variants: int = 10  # trajectories per group, the source included
    max_length_ratio: float = 1.25  # variant length cap relative to the source
    max_length: int = 200  # absolute cap (a longer source keeps its own length as cap)
    min_extra: int = 8  # short sources may always grow by this many actions
    max_flip_extra: int = 4  # flip_turn only where N - 2k <= this
    max_ops: int = 3  # operators composed per candidate (1..max_ops)
    max_tries: int = 400  # candidates drawn per group before giving up
    keep_end_heading: bool = True  # variants end facing the source's final heading
    weights: tuple[float, ...] = (0.3, 0.3, 0.1, 0.15, 0.15)  # in OPERATORS order

    def __post_init__(self):
        # groups need two members: a contrastive loss has no positive in a group of one
        check_int("augmentation", "variants", self.variants, low=2)
        check_float("augmentation", "max_length_ratio", self.max_length_ratio, low=0, low_open=True)
        check_int("augmentation", "max_length", self.max_length, low=1)
        for name in ("min_extra", "max_flip_extra"):
            check_int("augmentation", name, getattr(self, name), low=0)
        for name in ("max_ops", "max_tries"):
            check_int("augmentation", name, getattr(self, name), low=1)
        check_type("augmentation", "keep_end_heading", self.keep_end_heading, bool)
        self._check_weights()

    def _check_weights(self) -> None:
        """One finite non-negative weight per operator, not all zero."""
        w = self.weights
        if not isinstance(w, (tuple, list)) or len(w) != len(OPERATORS):
            raise InputError(f"augmentation option weights: expected {len(OPERATORS)} numbers "
                             f"({', '.join(OPERATORS)}), got {w!r}")
        for name, v in zip(OPERATORS, w):
            check_float("augmentation", f"weights ({name})", v, low=0)
        if sum(w) <= 0:
            raise InputError("augmentation option weights: at least one operator needs a weight above 0")

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------- lattice decomposition

def decompose(actions) -> tuple[list[int], int, bool]:
    """Split actions into the heading (in turn units) of each forward step, the final
    heading, and whether the path ends with STOP. Headings are unwrapped integers."""
    k, steps, has_stop = 0, [], False
    for i, a in enumerate(actions):
        a = int(a)
        if a == FORWARD:
            steps.append(k)
        elif a == TURN_LEFT:
            k += 1
        elif a == TURN_RIGHT:
            k -= 1
        elif a == STOP and i == len(actions) - 1:
            has_stop = True
    return steps, k, has_stop


def _turn(frm: int, to: int, rng, circle: int) -> list[int]:
    """Shortest rotation from heading ``frm`` to ``to`` (mod circle) as turn actions."""
    delta = (to - frm) % circle
    if delta == circle // 2:
        return [TURN_LEFT] * delta if rng.random() < 0.5 else [TURN_RIGHT] * delta
    return [TURN_LEFT] * delta if delta < circle // 2 else [TURN_RIGHT] * (circle - delta)


def compose(steps: list[int], end_heading: int, has_stop: bool, rng, keep_end_heading: bool = True,
            circle: int = 24) -> list[int]:
    """Inverse of :func:`decompose` with shortest turns between consecutive steps
    (``circle`` turns make a full circle)."""
    out, k = [], 0
    for h in steps:
        if (h - k) % circle:
            out += _turn(k, h, rng, circle)
        k = h
        out.append(FORWARD)
    if keep_end_heading and (end_heading - k) % circle:
        out += _turn(k, end_heading, rng, circle)
    if has_stop:
        out.append(STOP)
    return out


def _runs(steps: list[int], circle: int) -> list[tuple[int, int, int]]:
    """Straight runs as (start index, length, heading mod circle)."""
    runs, i = [], 0
    while i < len(steps):
        j = i
        while j < len(steps) and (steps[j] - steps[i]) % circle == 0:
            j += 1
        runs.append((i, j - i, steps[i] % circle))
        i = j
    return runs


# ---------------------------------------------------------------- operators on step lists

def swap_runs(steps, rng, circle: int):
    runs = _runs(steps, circle)
    if len(runs) < 2:
        return None
    i, j = sorted(rng.choice(len(runs), size=2, replace=False))
    (si, ni, _), (sj, nj, _) = runs[i], runs[j]
    return steps[:si] + steps[sj:sj + nj] + steps[si + ni:sj] + steps[si:si + ni] + steps[sj + nj:]


def move_chunk(steps, rng, circle: int):
    runs = _runs(steps, circle)
    if len(runs) < 2:
        return None
    r = int(rng.integers(len(runs)))
    s, n, _ = runs[r]
    m = int(rng.integers(1, n + 1))
    start = s + int(rng.integers(0, n - m + 1))
    chunk, rest = steps[start:start + m], steps[:start] + steps[start + m:]
    bounds = [b for b in {0, len(rest), *(x[0] for x in _runs(rest, circle))} if b != start]
    if not bounds:
        return None
    b = int(rng.choice(sorted(bounds)))
    return rest[:b] + chunk + rest[b:]


def zigzag(steps, rng, circle: int):
    runs = [x for x in _runs(steps, circle) if x[1] >= 2]
    if not runs or circle % 6:  # 60 degrees must be a whole number of turns
        return None
    sixty = circle // 6
    s, n, _ = runs[int(rng.integers(len(runs)))]
    a = int(rng.integers(1, n // 2 + 1))
    start = s + int(rng.integers(0, n - a + 1))
    h = steps[start]
    first, second = (h + sixty, h - sixty) if rng.random() < 0.5 else (h - sixty, h + sixty)
    return steps[:start] + [first] * a + [second] * a + steps[start + a:]


# ---------------------------------------------------------------- operators on action lists

def look_around(actions, rng):
    body = actions[:-1] if actions and actions[-1] == STOP else actions
    j = int(rng.integers(1, 4))
    pair = [TURN_LEFT] * j + [TURN_RIGHT] * j if rng.random() < 0.5 else [TURN_RIGHT] * j + [TURN_LEFT] * j
    pos = int(rng.integers(0, len(body) + 1))
    return actions[:pos] + pair + actions[pos:]


def flip_turn(actions, rng, max_extra: int, circle: int):
    cands, i = [], 0
    while i < len(actions):
        if actions[i] in (TURN_LEFT, TURN_RIGHT):
            j = i
            while j < len(actions) and actions[j] == actions[i]:
                j += 1
            if 0 <= circle - 2 * (j - i) <= max_extra:
                cands.append((i, j))
            i = j
        else:
            i += 1
    if not cands:
        return None
    i, j = cands[int(rng.integers(len(cands)))]
    other = TURN_RIGHT if actions[i] == TURN_LEFT else TURN_LEFT
    return actions[:i] + [other] * (circle - (j - i)) + actions[j:]


# ---------------------------------------------------------------- groups

def _candidate(source: list[int], steps, end_k, has_stop, cfg: AugmentConfig, rng, circle: int):
    """Compose 1..max_ops random operators; return (actions, names) or None."""
    p = np.asarray(cfg.weights, dtype=np.float64)
    names = list(rng.choice(OPERATORS, size=int(rng.integers(1, cfg.max_ops + 1)), p=p / p.sum()))
    cur_steps, step_ops, action_ops = list(steps), [], []
    for name in names:  # step-level operators first, then action-level ones
        if name in ("swap_runs", "move_chunk", "zigzag"):
            new = {"swap_runs": swap_runs, "move_chunk": move_chunk, "zigzag": zigzag}[name](cur_steps, rng, circle)
            if new is not None:
                cur_steps, step_ops = new, step_ops + [name]
        else:
            action_ops.append(name)
    actions = compose(cur_steps, end_k, has_stop, rng, cfg.keep_end_heading, circle) if step_ops else list(source)
    applied = list(step_ops)
    for name in action_ops:
        new = (look_around(actions, rng) if name == "look_around"
               else flip_turn(actions, rng, cfg.max_flip_extra, circle))
        if new is not None:
            actions, applied = new, applied + [name]
    return (actions, applied) if applied else None


def length_cap(n: int, cfg: AugmentConfig) -> int:
    """Longest variant allowed for a source of ``n`` actions."""
    relative = max(math.ceil(cfg.max_length_ratio * n), n + cfg.min_extra)
    return max(n, min(relative, cfg.max_length))


def lattice_circle(kin: Kinematics) -> int:
    """Turn actions in a full circle; the operators need a whole number."""
    n = kin.turns_per_circle
    if n is None:
        raise InputError(f"augmentation needs a turn angle that divides 360 degrees, got {kin.turn_angle_deg}")
    return n


def augment_group(source, cfg: AugmentConfig, rng: np.random.Generator,
                  extra: Sequence[tuple[list[int], list[str]]] = (),
                  kin: Kinematics = Kinematics()) -> list[tuple[list[int], list[str]]]:
    """Build one group: the source first, then ``extra``, then distinct variants up to ``cfg.variants``.

    Args:
        source: the source trajectory's actions.
        extra: members given from outside (real executions of the same path) as
            ``(actions, labels)``; kept as they are, and no variant repeats them.
        kin: the lattice (the turn angle sets how many turns make a circle).
    Returns:
        list of ``(actions, operators applied)``; shorter than ``cfg.variants`` only if
        ``cfg.max_tries`` candidates did not yield enough distinct variants.
    """
    source = [int(a) for a in parse_actions(source)]  # an id outside 0-3 is refused, not grouped
    if not source:
        raise InputError("augmentation needs a non-empty source trajectory")
    circle = lattice_circle(kin)
    steps, end_k, has_stop = decompose(source)
    cap = length_cap(len(source), cfg)
    group, seen = [(source, [])], {tuple(source)}
    for acts, labels in extra:
        if tuple(acts) not in seen and len(group) < cfg.variants:
            seen.add(tuple(acts))
            group.append((list(acts), list(labels)))
    for _ in range(cfg.max_tries):
        if len(group) >= cfg.variants:
            break
        cand = _candidate(source, steps, end_k, has_stop, cfg, rng, circle)
        if cand is None or len(cand[0]) > cap or tuple(cand[0]) in seen:
            continue
        seen.add(tuple(cand[0]))
        group.append(cand)
    return group
