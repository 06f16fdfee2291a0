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

Path-shape queries (what a fixed summary of the end pose and the counts cannot all answer):

- ``home_direction``: where the start lies now, relative to the robot's heading, in 90 degree
  sectors: ``ahead`` (bearing within 45 degrees), ``left``, ``right``, ``behind``; ``here``
  when the robot is closer than one step (0.25 m) to it. A bearing exactly on a sector edge
  counts for both sectors. This is path integration: the homing vector.
- ``first_turn``: direction of the first turn action (``left``, ``right``, ``none``).
- ``farthest``: the farthest straight-line distance from the start ever reached, in the bins
  of ``distance``.
- ``revisit``: ``yes`` when the path comes within 0.5 m of an earlier point (the start
  included) after having gone at least 2 m from it.
- ``turning_half``: which half of the path (by action count; the second half takes the
  extra action of an odd length) holds more turn actions: ``first``, ``second``, ``equal``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .errors import InputError
from .features.actions import FORWARD, TURN_LEFT, TURN_RIGHT, Kinematics, turn_runs, turn_units
from .features.motion import integrate_actions


@dataclass(frozen=True)
class Query:
    name: str
    question: str
    choices: tuple[str, ...]
    answer: Callable[[np.ndarray, Kinematics], tuple[str, frozenset]]  # (actions, lattice) -> (canonical, all correct)


def net_turn_units(a) -> int:
    """Net turning in turns of the lattice, left positive (unbounded: two full circles left is
    ``2 * lattice_headings``)."""
    return int(turn_units(np.asarray(a)).sum())


def lattice_headings(kin: Kinematics = Kinematics()) -> int:
    """Headings on the turn lattice: 24 for 15-degree turns."""
    n = 360.0 / kin.turn_angle_deg
    if abs(n - round(n)) > 1e-9:
        raise InputError(f"turn angle {kin.turn_angle_deg} degrees does not divide the circle into a lattice")
    return round(n)


def heading_class(a, kin: Kinematics = Kinematics()) -> int:
    """The net heading as a class of the turn lattice, in [0, lattice_headings): 0 is Q1's
    ``same``, half of the lattice its ``behind``, below half ``left``."""
    return net_turn_units(a) % lattice_headings(kin)


def heading_edge_turns(a, kin: Kinematics = Kinematics()) -> int:
    """Turns from the net heading to the nearer of 0 and 180 degrees (Q1's point classes; a
    lattice of an odd number of headings has no 180, and its half-way class stands for it)."""
    n, k = lattice_headings(kin), heading_class(a, kin)
    return min(k, n - k, abs(k - n // 2))


def _q1(a, kin):
    deg = (net_turn_units(a) * kin.turn_angle_deg) % 360.0  # [0, 360)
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
    n = net_turn_units(a)
    ans = "balanced" if n == 0 else ("left" if n > 0 else "right")
    return ans, frozenset([ans])


def _bin(value, edges, labels):
    for edge, label in zip(edges, labels):
        if value < edge:
            return label
    return labels[-1]


TURN_BINS = ("0-4", "5-9", "10-19", "20-29", "30+")
DISTANCE_EDGES = (1, 3, 6, 10)
DISTANCE_BINS = ("<1 m", "1-3 m", "3-6 m", "6-10 m", ">=10 m")


def _turn_count(a, kin):
    ans = _bin(turn_runs(a), [5, 10, 20, 30], TURN_BINS)
    return ans, frozenset([ans])


def _distance(a, kin):
    d = float(np.linalg.norm(integrate_actions(a, kin).c[-1]))
    ans = _bin(d, DISTANCE_EDGES, DISTANCE_BINS)
    return ans, frozenset([ans])


def _last_turn(a, kin):
    turns = a[(a == TURN_LEFT) | (a == TURN_RIGHT)]
    ans = "none" if turns.size == 0 else ("left" if turns[-1] == TURN_LEFT else "right")
    return ans, frozenset([ans])


# ---------------------------------------------------------------- path-shape queries
# These need the path, not only where it ends (home_direction is the exception: it is path
# integration, the end pose seen from the robot).

HOME_SECTOR_DEG = 45.0  # ahead is [-45, 45], left (45, 135), behind [135, 180] and (-180, -135]
HOME_NEAR_M = 0.25  # closer than one step to the start: "here" (no direction)
_ANGLE_TOL = 1e-6  # degrees; a bearing on a sector edge counts for both sectors


def home_bearing(a: np.ndarray, kin: Kinematics = Kinematics()) -> tuple[float, float]:
    """(distance to the start, bearing of the start in degrees) seen from the robot's final pose;
    bearing 0 is straight ahead, positive to the left, in (-180, 180]."""
    s = integrate_actions(a, kin)
    return _bearing_home(s.c[-1], s.theta[-1])


def _bearing_home(c_end: np.ndarray, theta_end: float) -> tuple[float, float]:
    back = -np.asarray(c_end, np.float64)  # (2,) from the robot to the start, in the start frame
    dist = float(np.hypot(*back))
    bearing = math.degrees(math.atan2(back[1], back[0]) - theta_end)
    bearing = (bearing + 180.0) % 360.0 - 180.0  # [-180, 180)
    return dist, (180.0 if bearing == -180.0 else bearing)


def _home_direction(a, kin):
    return _home_sector(*home_bearing(a, kin))


def _home_sector(dist: float, b: float):
    if dist < HOME_NEAR_M - 1e-6:  # one step away (0.25 m, up to rounding) is not here
        return "here", frozenset(["here"])
    edge = HOME_SECTOR_DEG
    sectors = {"ahead": abs(b) <= edge + _ANGLE_TOL,
               "left": edge - _ANGLE_TOL <= b <= 180 - edge + _ANGLE_TOL,
               "right": -(180 - edge) - _ANGLE_TOL <= b <= -edge + _ANGLE_TOL,
               "behind": abs(b) >= 180 - edge - _ANGLE_TOL}
    ok = [k for k in ("ahead", "left", "right", "behind") if sectors[k]]
    return ok[0], frozenset(ok)


def _first_turn(a, kin):
    turns = a[(a == TURN_LEFT) | (a == TURN_RIGHT)]
    ans = "none" if turns.size == 0 else ("left" if turns[0] == TURN_LEFT else "right")
    return ans, frozenset([ans])


def _farthest(a, kin):
    d = float(np.linalg.norm(integrate_actions(a, kin).c, axis=1).max())
    ans = _bin(d, DISTANCE_EDGES, DISTANCE_BINS)
    return ans, frozenset([ans])


REVISIT_NEAR_M = 0.5
REVISIT_AWAY_M = 2.0


def revisits(a: np.ndarray, kin: Kinematics = Kinematics(), near: float = REVISIT_NEAR_M,
             away: float = REVISIT_AWAY_M) -> bool:
    """Whether the path comes back within ``near`` metres of an earlier point (the start
    included) after having gone at least ``away`` metres from it."""
    return _revisits_at(np.vstack([np.zeros((1, 2)), integrate_actions(a, kin).c]), near, away)


def _revisits_at(c: np.ndarray, near: float = REVISIT_NEAR_M, away: float = REVISIT_AWAY_M) -> bool:
    """:func:`revisits` on positions (P, 2), the start first."""
    c = c[np.concatenate([[True], np.any(np.diff(c, axis=0) != 0, axis=1)])]  # turning in place adds nothing
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)  # (P, P)
    later = np.triu(np.ones_like(d, dtype=bool), 1)
    gone = np.maximum.accumulate(np.where(later, d, 0.0), axis=1)  # farthest from point i up to j
    return bool(np.any(later & (d < near) & (gone >= away)))


def _revisit(a, kin):
    ans = "yes" if revisits(a, kin) else "no"
    return ans, frozenset([ans])


def _turning_half(a, kin):
    h = len(a) // 2  # the second half has the extra action of an odd length
    first = int(((a[:h] == TURN_LEFT) | (a[:h] == TURN_RIGHT)).sum())
    second = int(((a[h:] == TURN_LEFT) | (a[h:] == TURN_RIGHT)).sum())
    ans = "equal" if first == second else ("first" if first > second else "second")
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
    Query("home_direction", "Where is the starting point now, seen from the robot? Answer ahead, left, right, "
                            "behind or here.", ("ahead", "left", "right", "behind", "here"), _home_direction),
    Query("first_turn", "Which way was the robot's first turn? Answer left, right or none.",
          ("left", "right", "none"), _first_turn),
    Query("farthest", "What is the farthest the robot has been from where it started? Answer <1 m, 1-3 m, "
                      "3-6 m, 6-10 m or >=10 m.", DISTANCE_BINS, _farthest),
    Query("revisit", "Has the robot come back to a place it had left, after going at least 2 m away? "
                     "Answer yes or no.", ("yes", "no"), _revisit),
    Query("turning_half", "Did the robot turn more in the first half of the path or in the second half? "
                          "Answer first, second or equal.", ("first", "second", "equal"), _turning_half),
]}
PAPER_QUERIES = ("q1", "q2")
END_QUERIES = ("q1", "q2", "net_turn", "turn_count", "distance", "last_turn")  # functions of a few counts
PATH_SHAPE_QUERIES = ("home_direction", "first_turn", "farthest", "revisit", "turning_half")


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


def on_boundary(name: str, actions_list: Sequence[Sequence[int]], kin: Kinematics = Kinematics()) -> np.ndarray:
    """Whether one more action (forward, turn left or turn right) would change a trajectory's
    correct answers: the items that sit next to an answer boundary.

    For ``q1`` these are the headings 0, 180 and the four one turn from them; for ``q2`` the
    near-ties of the action counts. They are the answers a model gets wrong when it knows
    the heading or the counts only roughly (``training.align`` draws them more often).
    """
    q = get_query(name)
    out = np.zeros(len(actions_list), dtype=bool)
    for j, a in enumerate(actions_list):
        a = np.asarray(a)
        correct = q.answer(a, kin)[1]
        out[j] = any(q.answer(np.append(a, act).astype(a.dtype, copy=False), kin)[1] != correct
                     for act in (FORWARD, TURN_LEFT, TURN_RIGHT))
    return out


# ---------------------------------------------------------------- truth from poses
# On a robot the true poses are off the lattice. The queries of the path's geometry are then
# answered from them, a heading class by angle ranges half a lattice turn wide around the
# point classes (Q1's ``same`` is |heading| < 7.5 degrees, ``behind`` |heading| > 172.5; a heading
# on an edge counts for both classes); the queries of what was done (q2, turn_count, the first
# and last turn, turning_half) stay the commands' answers. With no noise the answers are the
# lattice's (tests/test_robot.py).
POSE_QUERIES = ("q1", "net_turn", "distance", "home_direction", "farthest", "revisit")


def turned_degrees(poses) -> float:
    """How far ``poses`` (T+1, 3) turned from the first to the last, in degrees, unwrapped
    (a full circle left is +360): the net heading every pose-based answer reads."""
    theta = np.unwrap(np.asarray(poses, np.float64)[:, 2])
    return math.degrees(theta[-1] - theta[0])


HEADING_EDGE_QUERIES = ("q1", "net_turn")  # queries whose answer changes at a heading edge


def near_heading_edge(name: str, poses, kin: Kinematics = Kinematics()) -> bool:
    """Whether the net heading of ``poses`` lies within half a lattice turn of an edge of
    ``name``'s answers (q1: +-7.5 and +-172.5 degrees, net_turn: +-7.5): a noisy execution's
    counterpart of :func:`on_boundary`, the items a memory gets wrong when it knows the heading
    only roughly."""
    if name not in HEADING_EDGE_QUERIES:
        raise InputError(f"{name} has no heading edges (only {', '.join(HEADING_EDGE_QUERIES)})")
    half, turned = kin.turn_angle_deg / 2, turned_degrees(poses)
    near = half - 1e-6  # the lattice's headings, exactly half a turn from an edge, are not near it
    if name == "net_turn":
        return abs(abs(turned) - half) < near
    h = abs((turned + 180.0) % 360.0 - 180.0)
    return min(abs(h - half), abs(h - (180.0 - half))) < near


def answer_from_poses(name: str, actions, poses, kin: Kinematics = Kinematics()) -> tuple[str, frozenset]:
    """(canonical, all correct) of query ``name`` for commands ``actions`` (T,) executed along
    ``poses`` (T+1, 3) as (x, y, theta) from the start (any frame: read in the start's)."""
    q = get_query(name)
    a = np.asarray(actions)
    if name not in POSE_QUERIES:
        return q.answer(a, kin)
    p = np.asarray(poses, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) != len(a) + 1 or not np.isfinite(p).all():
        raise InputError(f"poses must be finite, of shape (T+1, 3) for {len(a)} actions, got {p.shape}")
    theta = np.unwrap(p[:, 2]) - np.unwrap(p[:, 2])[0]
    c0 = math.cos(p[0, 2]), math.sin(p[0, 2])
    rel = p[:, :2] - p[0, :2]
    c = np.column_stack([rel[:, 0] * c0[0] + rel[:, 1] * c0[1], -rel[:, 0] * c0[1] + rel[:, 1] * c0[0]])
    c = np.round(c, 9)  # a frame change must not move a point across a bin edge by rounding error
    half = kin.turn_angle_deg / 2
    turned = turned_degrees(p)
    if name == "q1":
        h = (turned + 180.0) % 360.0 - 180.0  # [-180, 180)
        h = 180.0 if h == -180.0 else h
        ok = {"same": abs(h) <= half, "behind": abs(h) >= 180 - half,
              "left": half <= h <= 180 - half, "right": -(180 - half) <= h <= -half}
        ok = [k for k in ("same", "behind", "left", "right") if ok[k]]
        return ok[0], frozenset(ok)
    if name == "net_turn":
        ok = [k for k, v in (("balanced", abs(turned) <= half), ("left", turned >= half),
                             ("right", turned <= -half)) if v]
        return ok[0], frozenset(ok)
    if name in ("distance", "farthest"):
        d = float(np.linalg.norm(c[-1])) if name == "distance" else float(np.linalg.norm(c, axis=1).max())
        ans = _bin(d, DISTANCE_EDGES, DISTANCE_BINS)
        return ans, frozenset([ans])
    if name == "home_direction":
        return _home_sector(*_bearing_home(c[-1], theta[-1]))
    ans = "yes" if _revisits_at(c) else "no"
    return ans, frozenset([ans])
