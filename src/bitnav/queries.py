"""Trajectory queries with exact ground truth (Sec. IV-C and the ones a navigator needs).

Every query maps a trajectory's actions to a set of correct answers (more than one only
where the question's answer is tied) and a canonical answer, chosen from a fixed list
of choices. Headings are on the 15 degree lattice, so all comparisons are exact.

- ``q1`` (paper): final heading relative to the start, wrapped to (-180, 180]:
  ``left`` in (0, 180), ``right`` in (-180, 0), ``same`` at 0, ``behind`` at exactly 180.
  The paper's question does not say what "behind" is; here it is its own answer.
- ``q2`` (paper): most frequent of forward, turn left, turn right (STOP is not counted).
  Where counts tie, every tied action is correct; the canonical answer takes forward,
  then left, then right.
- ``net_turn``: whether the robot turned more to the left or to the right in total: the
  sign of the *unwrapped* sum of turns (``left``, ``right``, ``balanced``). It differs from
  q1 once the turns exceed half a circle.
- ``turn_count``: how many turns, counting each maximal run of turns in one direction as
  one turn, binned ``0-4``, ``5-9``, ``10-19``, ``20-29``, ``30+``.
- ``distance``: straight-line distance from the start, binned ``<1 m``, ``1-3 m``, ``3-6 m``,
  ``6-10 m``, ``>=10 m``.
- ``last_turn``: direction of the last turn action (``left``, ``right``, ``none``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .errors import InputError
from .features.actions import FORWARD, TURN_LEFT, TURN_RIGHT, Kinematics, turn_units
from .features.motion import integrate_actions


@dataclass(frozen=True)
class Query:
    name: str
    question: str
    choices: tuple[str, ...]
    answer: Callable[[np.ndarray, Kinematics], tuple[str, frozenset]]  # (actions, lattice) -> (canonical, all correct)


def _net_turn_units(a: np.ndarray) -> int:
    return int(turn_units(a).sum())


def _q1(a, kin):
    deg = (_net_turn_units(a) * kin.turn_angle_deg) % 360.0  # [0, 360)
    if deg == 0:
        ans = "same"
    elif deg == 180:
        ans = "behind"
    else:
        ans = "left" if deg < 180 else "right"
    return ans, frozenset([ans])


def _q2(a, kin):
    counts = {"forward": int((a == FORWARD).sum()), "turn left": int((a == TURN_LEFT).sum()),
              "turn right": int((a == TURN_RIGHT).sum())}
    best = max(counts.values())
    tied = [k for k, v in counts.items() if v == best]
    return tied[0], frozenset(tied)


def _net_turn(a, kin):
    n = _net_turn_units(a)
    ans = "balanced" if n == 0 else ("left" if n > 0 else "right")
    return ans, frozenset([ans])


def _bin(value, edges, labels):
    for edge, label in zip(edges, labels):
        if value < edge:
            return label
    return labels[-1]


def turn_events(a: np.ndarray) -> int:
    """Number of maximal runs of same-direction turn actions."""
    t = np.where(a == TURN_LEFT, 1, np.where(a == TURN_RIGHT, -1, 0))
    starts = (t != 0) & (np.concatenate([[0], t[:-1]]) != t)
    return int(starts.sum())


TURN_BINS = ("0-4", "5-9", "10-19", "20-29", "30+")


def _turn_count(a, kin):
    ans = _bin(turn_events(a), [5, 10, 20, 30], TURN_BINS)
    return ans, frozenset([ans])


def _distance(a, kin):
    d = float(np.linalg.norm(integrate_actions(a, kin).c[-1]))
    ans = _bin(d, [1, 3, 6, 10], ["<1 m", "1-3 m", "3-6 m", "6-10 m", ">=10 m"])
    return ans, frozenset([ans])


def _last_turn(a, kin):
    turns = a[(a == TURN_LEFT) | (a == TURN_RIGHT)]
    ans = "none" if turns.size == 0 else ("left" if turns[-1] == TURN_LEFT else "right")
    return ans, frozenset([ans])


QUERIES: dict[str, Query] = {q.name: q for q in [
    Query("q1", "After all the turns, is the robot facing more to the left or to the right of its starting "
                "direction? Answer left, right, same or behind.", ("left", "right", "same", "behind"), _q1),
    Query("q2", "Which action appears most often in the path? Answer forward, turn left or turn right.",
          ("forward", "turn left", "turn right"), _q2),
    Query("net_turn", "Has the robot turned more to the left or to the right in total? Answer left, right "
                      "or balanced.", ("left", "right", "balanced"), _net_turn),
    Query("turn_count", "How many turns has the robot made? Answer 0-4, 5-9, 10-19, 20-29 or 30+.",
          TURN_BINS, _turn_count),
    Query("distance", "How far is the robot from where it started? Answer <1 m, 1-3 m, 3-6 m, 6-10 m or >=10 m.",
          ("<1 m", "1-3 m", "3-6 m", "6-10 m", ">=10 m"), _distance),
    Query("last_turn", "Which way was the robot's last turn? Answer left, right or none.",
          ("left", "right", "none"), _last_turn),
]}


def get_query(name: str) -> Query:
    if name not in QUERIES:
        raise InputError(f"unknown query {name!r} (choose from {', '.join(QUERIES)})")
    return QUERIES[name]


def answers(name: str, actions_list: Sequence[Sequence[int]],
            kin: Kinematics = Kinematics()) -> tuple[list[str], list[frozenset]]:
    """Canonical and all-correct answers of one query over many trajectories on the lattice ``kin``."""
    q = get_query(name)
    out = [q.answer(np.asarray(a), kin) for a in actions_list]
    return [c for c, _ in out], [s for _, s in out]
