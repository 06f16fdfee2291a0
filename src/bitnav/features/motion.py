"""Motion features m_t of Eq. (2)-(6) and the ablation feature sets of Fig. 5.

Conventions. The local frame has its origin at the start pose, x along the starting
heading and y to its left; theta is the accumulated heading, counter-clockwise positive,
so turn-left adds alpha (Eq. 3). Forward moves by d along (cos theta_t, sin theta_t)
(Eq. 5-6). A stop step moves nothing and has both flags zero.

Feature sets (columns, in order):

- ``7d``: [c_x, c_y, sin theta, cos theta, d_theta, f_fwd, f_turn]  (Eq. 2)
- ``5d``: [c_x, c_y, d_theta, f_fwd, f_turn]
- ``3d``: [delta_x, sin theta, cos theta], where delta_x is the step's displacement along
  the current heading (d for an ideal forward step, 0 otherwise)
- ``2d``: [f_fwd, f_turn]
- ``7d_cmd``: the 7-D features of the motion, then [c_x, c_y, sin theta, cos theta, d_theta]
  dead-reckoned from the commands (``cmd:`` columns): both channels of a robot's step, the
  measured motion and what was sent. On the lattice both halves are equal; from measured
  poses (:func:`motion_features_from_poses`) the first half is the odometry's.

Angles are in radians, positions in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import InputError
from .actions import FORWARD, TURN_LEFT, TURN_RIGHT, Kinematics, heading_units, parse_actions, turn_units

FEATURE_COLUMNS = ("c_x", "c_y", "sin_theta", "cos_theta", "d_theta", "f_fwd", "f_turn", "delta_x")
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "7d": ("c_x", "c_y", "sin_theta", "cos_theta", "d_theta", "f_fwd", "f_turn"),
    "5d": ("c_x", "c_y", "d_theta", "f_fwd", "f_turn"),
    "3d": ("delta_x", "sin_theta", "cos_theta"),
    "2d": ("f_fwd", "f_turn"),
    "7d_cmd": ("c_x", "c_y", "sin_theta", "cos_theta", "d_theta", "f_fwd", "f_turn",
               "cmd:c_x", "cmd:c_y", "cmd:sin_theta", "cmd:cos_theta", "cmd:d_theta"),
}
CMD = "cmd:"  # a column of the commands' dead reckoning, not of the measured motion


def feature_dim(feature_set: str) -> int:
    """Number of columns of a feature set."""
    return len(_columns(feature_set))


def _columns(feature_set: str) -> list[int]:
    if feature_set not in FEATURE_SETS:
        raise InputError(f"unknown feature set {feature_set!r} (choose from {', '.join(FEATURE_SETS)})")
    return list(range(len(FEATURE_SETS[feature_set])))


def needs_commands(feature_set: str) -> bool:
    """Whether a feature set reads the commands' own dead reckoning (``cmd:`` columns)."""
    return any(c.startswith(CMD) for c in FEATURE_SETS[feature_set])


@dataclass
class Integrated:
    """Per-step geometric state of a trajectory, all arrays of length T."""

    c: np.ndarray  # (T, 2) cumulative position c_t
    theta: np.ndarray  # (T,) accumulated heading theta_t
    d_theta: np.ndarray  # (T,)
    f_fwd: np.ndarray  # (T,)
    f_turn: np.ndarray  # (T,)
    delta_x: np.ndarray  # (T,) displacement along the heading


# The one map from a feature column to the geometric state it is computed from; it serves
# whole arrays here and single steps in the streaming memory (scalars work the same way).
COLUMN_VALUE = {
    "c_x": lambda c, theta, d_theta, f_fwd, f_turn, delta_x: c[..., 0],
    "c_y": lambda c, theta, d_theta, f_fwd, f_turn, delta_x: c[..., 1],
    "sin_theta": lambda c, theta, d_theta, f_fwd, f_turn, delta_x: np.sin(theta),
    "cos_theta": lambda c, theta, d_theta, f_fwd, f_turn, delta_x: np.cos(theta),
    "d_theta": lambda c, theta, d_theta, f_fwd, f_turn, delta_x: d_theta,
    "f_fwd": lambda c, theta, d_theta, f_fwd, f_turn, delta_x: f_fwd,
    "f_turn": lambda c, theta, d_theta, f_fwd, f_turn, delta_x: f_turn,
    "delta_x": lambda c, theta, d_theta, f_fwd, f_turn, delta_x: delta_x,
}


def feature_row(feature_set: str, c, theta: float, d_theta: float, f_fwd: float, f_turn: float,
                delta_x: float, dtype=np.float32, cmd: tuple | None = None) -> np.ndarray:
    """One step's features (F,) from its geometric state (the streaming memory's row);
    ``cmd`` is the commands' state ``(c, theta, d_theta)`` for the ``cmd:`` columns (default:
    the same state)."""
    state = (c, theta, d_theta, f_fwd, f_turn, delta_x)
    cmd_state = state if cmd is None else (*cmd, f_fwd, f_turn, delta_x)
    return np.array([COLUMN_VALUE[name[len(CMD):]](*cmd_state) if name.startswith(CMD) else COLUMN_VALUE[name](*state)
                     for name in FEATURE_SETS[feature_set]], dtype=dtype)


def _stack(state: Integrated, feature_set: str, dtype, cmd: Integrated | None = None) -> np.ndarray:
    """Only the requested columns are computed, straight into the output dtype; ``cmd:``
    columns read ``cmd`` (default: ``state`` itself, as on the lattice)."""
    _columns(feature_set)
    cols = FEATURE_SETS[feature_set]
    args = (state.c, state.theta, state.d_theta, state.f_fwd, state.f_turn, state.delta_x)
    cmd = state if cmd is None else cmd
    cmd_args = (cmd.c, cmd.theta, cmd.d_theta, cmd.f_fwd, cmd.f_turn, cmd.delta_x)
    out = np.empty((len(state.theta), len(cols)), dtype=dtype)  # (T, F)
    for j, name in enumerate(cols):
        out[:, j] = COLUMN_VALUE[name[len(CMD):]](*cmd_args) if name.startswith(CMD) else COLUMN_VALUE[name](*args)
    return out


def integrate_actions(actions, kin: Kinematics = Kinematics()) -> Integrated:
    """Dead-reckon ideal actions (Eq. 3-6), vectorised with cumulative sums.

    Args:
        actions: sequence of action ids or names, length T >= 1.
    Returns:
        :class:`Integrated` with arrays of length T (the state *after* each step).
    """
    a = parse_actions(actions)
    if a.size == 0:
        raise InputError("empty trajectory: at least one action is needed")
    k = heading_units(a)  # (T,) whole turns keep theta exact over long paths
    theta = k * kin.turn_angle
    f_fwd = (a == FORWARD).astype(np.float64)
    step = kin.step_length * f_fwd[:, None] * np.column_stack([np.cos(theta), np.sin(theta)])  # (T, 2)
    return Integrated(
        c=np.cumsum(step, axis=0),
        theta=theta,
        d_theta=np.diff(k, prepend=0) * kin.turn_angle,
        f_fwd=f_fwd,
        f_turn=((a == TURN_LEFT) | (a == TURN_RIGHT)).astype(np.float64),
        delta_x=kin.step_length * f_fwd,
    )


def motion_features(actions, feature_set: str = "7d", kin: Kinematics = Kinematics(),
                    dtype=np.float32) -> np.ndarray:
    """Motion features of one trajectory of ideal actions.

    Returns:
        array of shape (T, F), F = ``feature_dim(feature_set)``.
    """
    return _stack(integrate_actions(actions, kin), feature_set, dtype)


def motion_features_ragged(actions_list: Sequence[Sequence[int]] | Sequence[np.ndarray],
                           feature_set: str = "7d", kin: Kinematics = Kinematics(),
                           dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Motion features of many trajectories at once, without a per-trajectory loop.

    Cumulative sums run over the concatenation of all trajectories; each trajectory's
    offset is subtracted afterwards (integer heading counts make that exact).

    Returns:
        ``(features, offsets)``: features (sum T_i, F) and offsets (N+1,) such that
        trajectory i is ``features[offsets[i]:offsets[i+1]]``.
    """
    lengths = np.fromiter((len(x) for x in actions_list), dtype=np.int64, count=len(actions_list))
    if (lengths == 0).any():
        raise InputError(f"empty trajectory at index {int(np.argmin(lengths))}")
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    if len(actions_list) == 0:
        return np.zeros((0, feature_dim(feature_set)), dtype=dtype), offsets
    a = parse_actions(np.concatenate([np.asarray(x) for x in actions_list]))
    seg = np.repeat(np.arange(len(lengths)), lengths)  # (sum T,) trajectory index of each step
    turn = turn_units(a)  # (sum T,)
    k_all = np.cumsum(turn)
    k_before = np.concatenate([[0], k_all])[offsets[:-1]]  # heading count before each trajectory
    k = k_all - k_before[seg]
    theta = k * kin.turn_angle
    f_fwd = (a == FORWARD).astype(np.float64)
    step = kin.step_length * f_fwd[:, None] * np.column_stack([np.cos(theta), np.sin(theta)])
    c_all = np.cumsum(step, axis=0)
    c_before = np.concatenate([np.zeros((1, 2)), c_all])[offsets[:-1]]
    state = Integrated(
        c=c_all - c_before[seg], theta=theta, d_theta=turn * kin.turn_angle, f_fwd=f_fwd,
        f_turn=(turn != 0).astype(np.float64), delta_x=kin.step_length * f_fwd,
    )
    return _stack(state, feature_set, dtype), offsets


def motion_features_from_poses(poses, actions=None, feature_set: str = "7d",
                               move_eps: float = 0.02, turn_eps_deg: float = 1.0,
                               dtype=np.float32, kin: Kinematics = Kinematics()) -> np.ndarray:
    """Motion features from measured poses (odometry, or VLN-CE ground-truth locations).

    Args:
        poses: array (T+1, 3) of planar poses (x, y, theta): the start pose, then the pose
            after each of the T steps. Theta is counter-clockwise and forward is
            (cos theta, sin theta); any world frame works, the result is expressed in the
            start's local frame, so sliding, collisions and drift reach the features.
        actions: optional (T,) action ids; when given they set f_fwd and f_turn (and the
            ``cmd:`` columns of ``7d_cmd``, which needs them). Without them a step counts as
            forward when it moved more than ``move_eps`` metres and as a turn when it
            rotated more than ``turn_eps_deg`` degrees.
    Returns:
        array (T, F).
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"poses must have shape (T+1, 3) as (x, y, theta), got {p.shape}")
    if p.shape[0] < 2:
        raise InputError("empty trajectory: poses need the start and at least one step")
    if not np.isfinite(p).all():
        row = int(np.argmax(~np.isfinite(p).all(axis=1)))
        raise InputError(f"pose {row} is not finite: {p[row].tolist()}")
    theta_w = np.unwrap(p[:, 2])
    th0 = theta_w[0]
    rot = np.array([[np.cos(th0), np.sin(th0)], [-np.sin(th0), np.cos(th0)]])  # R(-theta_0)
    c = (p[:, :2] - p[0, :2]) @ rot.T  # (T+1, 2) in the start frame
    theta = theta_w - th0
    step = np.diff(c, axis=0)  # (T, 2)
    d_theta = np.diff(theta)
    heading = np.column_stack([np.cos(theta[1:]), np.sin(theta[1:])])
    _columns(feature_set)
    if needs_commands(feature_set) and actions is None:
        raise InputError(f"feature set {feature_set} reads the commands as well as the poses: pass the actions")
    if actions is not None:
        a = parse_actions(actions)
        if a.size != p.shape[0] - 1:
            raise InputError(f"{a.size} actions do not match {p.shape[0]} poses (expected T+1 poses for T actions)")
        f_fwd = (a == FORWARD).astype(np.float64)
        f_turn = ((a == TURN_LEFT) | (a == TURN_RIGHT)).astype(np.float64)
    else:
        f_fwd = (np.linalg.norm(step, axis=1) > move_eps).astype(np.float64)
        f_turn = (np.abs(d_theta) > np.radians(turn_eps_deg)).astype(np.float64)
    state = Integrated(c=c[1:], theta=theta[1:], d_theta=d_theta, f_fwd=f_fwd, f_turn=f_turn,
                       delta_x=(step * heading).sum(axis=1))
    return _stack(state, feature_set, dtype, integrate_actions(actions, kin) if needs_commands(feature_set) else None)


def end_pose(actions_list: Sequence, kin: Kinematics = Kinematics()) -> np.ndarray:
    """Dead-reckoned end pose (c_x, c_y, sin theta, cos theta) of each trajectory, (N, 4) float32."""
    feats, offsets = motion_features_ragged(actions_list, "7d", kin, dtype=np.float64)
    return feats[offsets[1:] - 1, :4].astype(np.float32)  # the last step's c, sin, cos


def resampled_path(actions_list: Sequence, points: int = 32, kin: Kinematics = Kinematics()) -> np.ndarray:
    """Each trajectory's positions at ``points`` equal fractions of its arc length, (N, 2 * points).

    A geometry-only description of the whole path (not just its end) for nearest-neighbour
    baselines; a path that never moves is its start repeated.
    """
    feats, offsets = motion_features_ragged(actions_list, "7d", kin, dtype=np.float64)
    out = np.empty((len(offsets) - 1, 2 * points), dtype=np.float32)
    frac = np.linspace(0.0, 1.0, points)
    for i in range(len(offsets) - 1):
        c = np.vstack([np.zeros((1, 2)), feats[offsets[i]:offsets[i + 1], :2]])  # (T+1, 2) from the start
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])  # arc length
        if s[-1] == 0:
            out[i] = 0.0
            continue
        keep = np.concatenate([[True], np.diff(s) > 0])  # turns add no arc length
        at = frac * s[-1]
        out[i] = np.column_stack([np.interp(at, s[keep], c[keep, 0]), np.interp(at, s[keep], c[keep, 1])]).ravel()
    return out
