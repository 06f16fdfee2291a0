"""Reconstruct lattice actions from reference-path waypoints.

R2R's train split publishes waypoints but no actions. :func:`follow_waypoints` drives an
ideal agent on the 15 degree / 0.25 m lattice through the waypoints, one target at a
time: an intermediate waypoint counts as reached within ``waypoint_radius`` metres, and
the episode ends with STOP within ``goal_radius`` of the last one.

Two steering policies:

- ``greedy`` (default): among the primitives "n turns one way, then one forward step"
  (|n| <= 11), take the first action of the one with the best reward, progress toward the
  target measured in steps minus ``primitive_cost`` per action. This is the rule of
  Habitat's greedy geodesic follower, which produced the official actions, with
  straight-line distance in place of geodesic distance (no scene meshes here).
- ``threshold``: turn toward the target while the heading error exceeds
  ``turn_threshold_deg``, otherwise step forward.

``bitnav data check-follower`` measures both against the official actions of a split;
docs/data.md gives the sweep that chose the defaults.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..configs import check_float, check_int, check_type
from ..errors import InputError
from ..features.actions import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, Kinematics, turn_units
from ..features.motion import integrate_actions
from .vlnce import Episode, habitat_to_planar, heading_from_quaternion

POLICIES = ("greedy", "threshold")

# Follower settings whose executions join the training groups as real positives
# (docs/encoder.md, "Real executions"), and the query sets of `bitnav eval cross-source`.
# `threshold-15` and `greedy-wr0.4` are in no training group: held-out policies.
TRAIN_EXECUTIONS = ("threshold-5", "threshold-10", "threshold-20", "greedy-wr0.25", "greedy-wr0.75",
                    "greedy-wr1.0")
CROSS_SOURCE_POLICIES = ("greedy", "threshold-10", "threshold-20", "greedy-wr1.0", "threshold-15",
                         "greedy-wr0.4")


@dataclass(frozen=True)
class FollowerConfig:
    policy: str = "greedy"
    primitive_cost: float = 0.0125  # greedy: reward cost per action of a primitive (in steps)
    turn_threshold_deg: float = 10.0  # threshold: re-aim when the heading error exceeds this
    waypoint_radius: float = 0.5  # an intermediate waypoint is reached within this (m)
    goal_radius: float = 0.5  # stop within this distance of the last waypoint (m)
    max_steps: int = 1000  # safety bound on the episode length
    step_length: float = 0.25
    turn_angle_deg: float = 15.0

    def __post_init__(self):
        check_type("follower", "policy", self.policy, str)
        if self.policy not in POLICIES:
            raise InputError(f"unknown follower policy {self.policy!r} (choose from {', '.join(POLICIES)})")
        check_float("follower", "primitive_cost", self.primitive_cost, low=0)
        # radii and angles of 0 or less can never be reached (the follower would walk to
        # max_steps) and would give nonsense figures in check-follower
        for name in ("turn_threshold_deg", "waypoint_radius", "goal_radius", "step_length"):
            check_float("follower", name, getattr(self, name), low=0, low_open=True)
        check_float("follower", "turn_angle_deg", self.turn_angle_deg, low=0, high=180, low_open=True)
        check_int("follower", "max_steps", self.max_steps, low=1)

    def to_dict(self) -> dict:
        return asdict(self)


def _wrap(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi


def _greedy_turn(u, v, theta, tu, tv, alpha, d, cost) -> int:
    """Signed turn count (left positive) of the best primitive [turn]*|n| + [forward]."""
    n = np.arange(-11, 12)
    th = theta + n * alpha
    dist_now = math.hypot(tu - u, tv - v)
    dist_after = np.hypot(tu - (u + d * np.cos(th)), tv - (v + d * np.sin(th)))  # (23,)
    reward = (dist_now - dist_after) / d - cost * (np.abs(n) + 1)
    return int(n[int(np.argmax(reward))])


def _float_array(x, what: str) -> np.ndarray:
    """``x`` as a float64 array; anything that is not numbers is refused by ``what``."""
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        shown = " ".join(repr(x).split())[:80]  # an array's repr spans lines
        raise InputError(f"{what}: expected numbers, got {shown}") from None


def follow_waypoints(start_uv, start_theta: float, waypoints_uv,
                     cfg: FollowerConfig = FollowerConfig()) -> np.ndarray:
    """Actions (int8, ending with STOP) that take an ideal agent through ``waypoints_uv``.

    Args:
        start_uv: (2,) start position in the planar frame (forward is (cos, sin) of theta).
        start_theta: start heading, radians.
        waypoints_uv: (K, 2) waypoints; a first waypoint equal to the start is harmless.
    Returns:
        (T,) int8 actions; at most ``cfg.max_steps`` moves before the STOP.
    """
    wp = _float_array(waypoints_uv, "waypoints")
    if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) == 0:
        raise InputError(f"waypoints must have shape (K, 2), got {wp.shape}")
    start_uv = _float_array(start_uv, "start position")
    if start_uv.shape != (2,):
        raise InputError(f"the start position must have shape (2,), got {start_uv.shape}")
    start_theta = _float_array(start_theta, "start heading")
    if start_theta.shape != ():
        raise InputError(f"the start heading must be one number, got shape {start_theta.shape}")
    start_theta = float(start_theta)
    if not (np.isfinite(wp).all() and np.isfinite(start_uv).all() and math.isfinite(start_theta)):
        raise InputError("waypoints or start pose hold NaN or infinite values")
    kin = Kinematics(cfg.step_length, cfg.turn_angle_deg)
    alpha, d = kin.turn_angle, kin.step_length
    thr = math.radians(cfg.turn_threshold_deg)
    u, v = float(start_uv[0]), float(start_uv[1])
    k = 0  # heading in turn units relative to the start keeps theta exact
    targets = [tuple(p) for p in wp]
    w, last = (1 if len(targets) > 1 else 0), len(targets) - 1
    actions: list[int] = []
    while len(actions) < cfg.max_steps:
        while w < last and math.hypot(targets[w][0] - u, targets[w][1] - v) < cfg.waypoint_radius:
            w += 1
        tu, tv = targets[w]
        if w == last and math.hypot(tu - u, tv - v) < cfg.goal_radius:
            break
        theta = start_theta + k * alpha
        if cfg.policy == "greedy":
            turn = _greedy_turn(u, v, theta, tu, tv, alpha, d, cfg.primitive_cost)
        else:
            err = _wrap(math.atan2(tv - v, tu - u) - theta)
            turn = 0 if abs(err) <= thr else (1 if err > 0 else -1)
        if turn > 0:
            actions.append(TURN_LEFT)
            k += 1
        elif turn < 0:
            actions.append(TURN_RIGHT)
            k -= 1
        else:
            actions.append(FORWARD)
            u += d * math.cos(theta)
            v += d * math.sin(theta)
    actions.append(STOP)
    return np.asarray(actions, dtype=np.int8)


def parse_policy(spec: str, base: "FollowerConfig | None" = None) -> FollowerConfig:
    """A follower setting from its short name: ``POLICY[-DEGREES][-wrRADIUS]``.

    ``greedy``, ``threshold-10`` (turn threshold 10 degrees), ``greedy-wr1.0`` (waypoint
    radius 1.0 m), ``threshold-20-wr0.75``. Other fields come from ``base`` (the defaults).
    """
    base = base or FollowerConfig()
    parts = str(spec).strip().split("-")
    if not parts or parts[0] not in POLICIES:
        raise InputError(f"unknown follower policy {spec!r} (expected greedy or threshold, then optional "
                         "-DEGREES and -wrRADIUS, e.g. threshold-10-wr0.75)")
    fields = {"policy": parts[0]}
    try:
        for p in parts[1:]:
            if p.startswith("wr"):
                fields["waypoint_radius"] = float(p[2:])
            elif parts[0] == "threshold" and "turn_threshold_deg" not in fields:
                fields["turn_threshold_deg"] = float(p)
            else:
                raise ValueError(p)
    except ValueError:
        raise InputError(f"unknown follower policy {spec!r} (expected greedy or threshold, then optional "
                         "-DEGREES and -wrRADIUS, e.g. threshold-10-wr0.75)") from None
    for k in ("waypoint_radius", "turn_threshold_deg"):
        if k in fields and not (math.isfinite(fields[k]) and fields[k] > 0):
            raise InputError(f"follower policy {spec!r}: {k} must be a positive number")
    return FollowerConfig(**{**base.to_dict(), **fields})


def follow_episode(ep: Episode, cfg: FollowerConfig = FollowerConfig()) -> np.ndarray:
    """Follower actions for one episode's reference path."""
    return follow_waypoints(habitat_to_planar(ep.start_position), heading_from_quaternion(ep.start_rotation),
                            habitat_to_planar(ep.reference_path), cfg)


def align_end_heading(actions: np.ndarray, reference: np.ndarray, kin: Kinematics = Kinematics()) -> np.ndarray:
    """``actions`` with the fewest turns added before its STOP so that it ends facing the
    way ``reference`` ends (the turns of a robot that faces the goal's direction on arrival).

    Follower settings reach the same end within centimetres but end one turn (15 degrees)
    to either side about half the time; as positives of one group that teaches the encoder
    that the end heading does not matter, which is what Q1 asks."""
    n = kin.turns_per_circle
    if n is None:
        raise InputError(f"aligning end headings needs a turn angle that divides 360 (got {kin.turn_angle_deg})")
    d = int(turn_units(reference).sum() - turn_units(actions).sum()) % n  # end headings in turns
    turns = [TURN_LEFT] * d if d <= n // 2 else [TURN_RIGHT] * (n - d)
    body = actions[:-1] if len(actions) and actions[-1] == STOP else actions
    return np.concatenate([body, np.asarray(turns, dtype=actions.dtype), np.asarray([STOP], dtype=actions.dtype)])


def follower_executions(ep: Episode, specs, reference: np.ndarray, max_length_ratio: float = 1.3,
                        max_count: int | None = None, same_end_heading: bool = False) -> list[tuple[str, np.ndarray]]:
    """Distinct executions of one path by several follower settings.

    Args:
        specs: policy names (:func:`parse_policy`).
        reference: the path's source actions; executions equal to it, or longer than
            ``max_length_ratio`` times it (a follower that looped), are left out.
        same_end_heading: turn each execution on the spot at its end to face the way the
            reference ends (:func:`align_end_heading`), so that the group shares its end pose.
    Returns:
        ``[(spec, actions)]`` in ``specs`` order, at most ``max_count``.
    """
    seen, out = {tuple(int(a) for a in reference)}, []
    for spec in specs:
        if max_count is not None and len(out) >= max_count:
            break
        acts = follow_episode(ep, parse_policy(spec))
        if same_end_heading:
            acts = align_end_heading(acts, reference)
        key = tuple(int(a) for a in acts)
        if key in seen or len(acts) > max_length_ratio * len(reference):
            continue
        seen.add(key)
        out.append((spec, acts))
    return out


def end_position_uv(ep: Episode, actions, kin: Kinematics = Kinematics()) -> np.ndarray:
    """World planar end position of ideal actions started from the episode's start pose."""
    c = integrate_actions(actions, kin).c[-1]
    th0 = heading_from_quaternion(ep.start_rotation)
    rot = np.array([[np.cos(th0), -np.sin(th0)], [np.sin(th0), np.cos(th0)]])
    return habitat_to_planar(ep.start_position) + rot @ c
