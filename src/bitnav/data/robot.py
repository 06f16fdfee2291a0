"""A robot's motion model: lattice commands executed with actuation noise, read by odometry.

Three channels of one execution, kept apart:

- **commands**: the actions sent (exact, on the 15 deg / 0.25 m lattice);
- **true poses**: where the robot went. A forward command moves ``d (1 + b_d + s_d N)``
  metres along the heading and ``l_b + l_s N`` metres sideways (to the left), and turns the
  heading by ``h_b + s_h N`` degrees on the way; with chance ``p_c`` it hits something and
  keeps only a fraction ``U(keep)`` of the step. A turn command turns ``alpha (1 + b_t) + s_t N``
  degrees (at least ``turn_floor`` x alpha) and shifts the robot by ``a_b + a_s N`` metres
  along its heading and ``w_b + w_s N`` sideways. Stop moves nothing. With ``truncate_sd``
  every N is a normal truncated at that many standard deviations.
- **measured poses**: what odometry reports, integrated from the true increments with their
  own errors: distance scaled by ``1 + e_d N`` a step, heading increments by ``1 + e_t N``,
  and a heading drift of ``k_m`` degrees per metre travelled plus ``k_r`` per radian
  turned, each with a random sign per episode (a miscalibrated wheel or gyro is biased
  one way). Collisions do not reach odometry that counts wheel turns: it reports the
  commanded distance (``slip_blind``).

All noise is drawn from ``numpy.random.default_rng(seed)``: one seed, one execution.
:data:`PRESETS` names the models the robustness evaluation sweeps; each records where its
figures come from.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..features.actions import FORWARD, TURN_LEFT, TURN_RIGHT, Kinematics, parse_actions


@dataclass(frozen=True)
class MotionModel:
    """Actuation noise and odometry error (see the module docstring for the symbols)."""

    name: str = "exact"
    dist_sd: float = 0.0  # s_d: forward distance noise, a fraction of the step
    dist_bias: float = 0.0  # b_d: forward distance bias, a fraction of the step
    turn_sd_deg: float = 0.0  # s_t: turn noise, degrees a turn
    turn_bias: float = 0.0  # b_t: turn bias, a fraction of alpha
    heading_sd_deg: float | None = None  # s_h: heading noise of a forward step (None: turn_sd_deg / 2)
    collision_p: float = 0.0  # p_c: chance a forward step is cut short
    collision_keep: tuple[float, float] = (0.0, 0.5)  # the fraction a cut step keeps, uniform
    odo_dist_sd: float = 0.0  # e_d: odometry distance noise, a fraction of the increment
    odo_turn_sd: float = 0.0  # e_t: odometry heading noise, a fraction of the increment
    odo_drift_deg_per_m: float = 0.0  # k_m
    odo_drift_deg_per_rad: float = 0.0  # k_r
    slip_blind: bool = True  # odometry reports the commanded distance of a cut step (and sees no sideways shift)
    heading_bias_deg: float = 0.0  # h_b: heading change of a forward step, degrees to the left
    lateral_sd_m: float = 0.0  # l_s: sideways shift of a forward step, metres
    lateral_bias_m: float = 0.0  # l_b: its mean, metres to the left
    turn_along_sd_m: float = 0.0  # a_s: shift along the heading during a turn, metres
    turn_along_bias_m: float = 0.0  # a_b
    turn_lateral_sd_m: float = 0.0  # w_s: sideways shift during a turn, metres
    turn_lateral_bias_m: float = 0.0  # w_b: to the left
    turn_floor: float = -math.inf  # a turn turns at least this fraction of alpha in its own direction
    truncate_sd: float | None = None  # every normal truncated at this many standard deviations
    source: str = ""  # where the figures come from

    def __post_init__(self):
        for k in ("dist_sd", "turn_sd_deg", "collision_p", "odo_dist_sd", "odo_turn_sd", "lateral_sd_m",
                  "turn_along_sd_m", "turn_lateral_sd_m"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"motion model {self.name}: {k} must be a finite number >= 0, got {v!r}")
        if self.collision_p > 1:
            raise InputError(f"motion model {self.name}: collision_p is a probability, got {self.collision_p}")
        for k in ("dist_bias", "turn_bias"):  # fractions of a step or turn: above -1, or it would move backwards
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and -1 < v < 10):
                raise InputError(f"motion model {self.name}: {k} must be a finite fraction in (-1, 10), got {v!r}")
        v = self.odo_drift_deg_per_rad
        if not (isinstance(v, (int, float)) and math.isfinite(v) and abs(v) < 1):
            raise InputError(f"motion model {self.name}: odo_drift_deg_per_rad must be finite and below 1 in size, got {v!r}")
        for k in ("heading_bias_deg", "lateral_bias_m", "turn_along_bias_m", "turn_lateral_bias_m", "odo_drift_deg_per_m"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and abs(v) < 90):
                raise InputError(f"motion model {self.name}: {k} must be a finite number below 90 in size, got {v!r}")
        if self.truncate_sd is not None and not (math.isfinite(self.truncate_sd) and self.truncate_sd > 0):
            raise InputError(f"motion model {self.name}: truncate_sd must be a positive number, got {self.truncate_sd!r}")
        if math.isnan(self.turn_floor) or self.turn_floor > 1:
            raise InputError(f"motion model {self.name}: turn_floor must be at most 1, got {self.turn_floor!r}")
        lo, hi = self.collision_keep
        if not 0 <= lo <= hi <= 1:
            raise InputError(f"motion model {self.name}: collision_keep must be 0 <= lo <= hi <= 1, got {self.collision_keep}")

    @property
    def forward_heading_sd_deg(self) -> float:
        return self.turn_sd_deg / 2 if self.heading_sd_deg is None else self.heading_sd_deg

    def to_dict(self) -> dict:
        return asdict(self)


ISSUE_56 = "the noisy robot of issue 56 (actuation noise only; its odometry reads the true pose)"
PYROBOT = ("PyRobot's actuation noise measured on the real {robot} with the ILQR controller (Murali et al., "
           "PyRobot, arXiv:1906.08236; the figures as habitat-sim's agent/controls/pyrobot_noisy_controls.py "
           "carries them, truncated at 3 sd); the odometry reads the true pose")


def pyrobot_model(name: str, robot: str, fwd: tuple, fwd_rot: tuple, turn: tuple, turn_rot: tuple,
                  step_m: float = 0.25, alpha_rad: float = math.radians(15)) -> MotionModel:
    """A preset from PyRobot's figures: each ``(mean, variance)`` pair in metres or radians, as
    measured for one forward or turn command (``fwd`` and ``turn``: along and sideways to the
    right; ``fwd_rot`` and ``turn_rot``: the heading change, to the left and beyond the turn),
    restated in this model's terms for the lattice's ``step_m`` and ``alpha_rad``."""
    (fa, fa_var), (fl, fl_var) = fwd
    (ta, ta_var), (tl, tl_var) = turn
    return MotionModel(name, dist_sd=math.sqrt(fa_var) / step_m, dist_bias=fa / step_m,
                       lateral_sd_m=math.sqrt(fl_var), lateral_bias_m=-fl,  # PyRobot's shift is to the right
                       heading_sd_deg=math.degrees(math.sqrt(fwd_rot[1])), heading_bias_deg=math.degrees(fwd_rot[0]),
                       turn_sd_deg=math.degrees(math.sqrt(turn_rot[1])), turn_bias=turn_rot[0] / alpha_rad,
                       turn_along_sd_m=math.sqrt(ta_var), turn_along_bias_m=ta,
                       turn_lateral_sd_m=math.sqrt(tl_var), turn_lateral_bias_m=-tl,
                       turn_floor=0.05, truncate_sd=3.0, slip_blind=False, source=PYROBOT.format(robot=robot))
PRESETS: dict[str, MotionModel] = {m.name: m for m in (
    MotionModel("exact", source="no noise: the commands' lattice poses"),
    MotionModel("act_2pct_0.5deg", dist_sd=0.02, turn_sd_deg=0.5, source=ISSUE_56),
    MotionModel("act_5pct_1deg", dist_sd=0.05, turn_sd_deg=1.0, source=ISSUE_56),
    MotionModel("act_5pct_2deg", dist_sd=0.05, turn_sd_deg=2.0, source=ISSUE_56),
    MotionModel("act_10pct_3deg", dist_sd=0.10, turn_sd_deg=3.0, source=ISSUE_56),
    pyrobot_model("locobot", "LoCoBot", ((0.014, 0.006), (0.009, 0.005)), (0.008, 0.004),
                  ((0.003, 0.002), (0.003, 0.003)), (0.023, 0.012)),
    pyrobot_model("locobot_lite", "LoCoBot-Lite", ((0.142, 0.008), (0.023, 0.008)), (0.031, 0.028),
                  ((0.002, 0.001), (0.002, 0.002)), (0.122, 0.03)),
    MotionModel("harsh", dist_sd=0.10, dist_bias=-0.05, turn_sd_deg=3.0, turn_bias=0.03, collision_p=0.05,
                odo_dist_sd=0.02, odo_turn_sd=0.02, odo_drift_deg_per_m=0.5, odo_drift_deg_per_rad=0.02,
                source="a stress setting, not a platform: act_10pct_3deg with biases, 5% collisions and drifting odometry"),
)}


def get_model(name_or_model: str | MotionModel) -> MotionModel:
    if isinstance(name_or_model, MotionModel):
        return name_or_model
    if name_or_model not in PRESETS:
        raise InputError(f"unknown motion model {name_or_model!r} (choose from {', '.join(PRESETS)})")
    return PRESETS[name_or_model]


def scaled(model: MotionModel, level: float) -> MotionModel:
    """``model`` with every noise and error multiplied by ``level`` (0: exact)."""
    if not (math.isfinite(level) and level >= 0):
        raise InputError(f"noise level must be a finite number >= 0, got {level}")
    fields = ("dist_sd", "dist_bias", "turn_sd_deg", "turn_bias", "odo_dist_sd", "odo_turn_sd",
              "odo_drift_deg_per_m", "odo_drift_deg_per_rad", "heading_bias_deg", "lateral_sd_m", "lateral_bias_m",
              "turn_along_sd_m", "turn_along_bias_m", "turn_lateral_sd_m", "turn_lateral_bias_m")
    kw = {k: getattr(model, k) * level for k in fields}
    kw["collision_p"] = min(1.0, model.collision_p * level)
    if model.heading_sd_deg is not None:
        kw["heading_sd_deg"] = model.heading_sd_deg * level
    return replace(model, name=f"{model.name}x{level:g}", **kw)


@dataclass
class Execution:
    """One execution of a command sequence: commands (T,), true and measured poses (T+1, 3)."""

    commands: np.ndarray
    true_poses: np.ndarray
    measured_poses: np.ndarray


def execute(actions, model: str | MotionModel = "exact", seed: int | Sequence[int] = 0,
            kin: Kinematics = Kinematics()) -> Execution:
    """Execute ``actions`` from the pose (0, 0, 0) under ``model``; seeded and reproducible."""
    m = get_model(model)
    a = parse_actions(actions)
    rng = np.random.default_rng(seed)
    T = a.size
    normal = (lambda size: rng.standard_normal(size)) if m.truncate_sd is None else \
        (lambda size: _truncated_normal(rng, m.truncate_sd, size))
    n = normal((T, 5))  # distance, turn, forward heading, odometry distance, odometry turn
    cut = rng.random(T) < m.collision_p
    keep = rng.uniform(*m.collision_keep, size=T)
    drift_sign = rng.choice([-1.0, 1.0], size=2)  # per metre, per radian
    shifts = m.lateral_sd_m or m.lateral_bias_m or m.turn_along_sd_m or m.turn_along_bias_m or \
        m.turn_lateral_sd_m or m.turn_lateral_bias_m
    s = normal((T, 3)) if shifts else np.zeros((T, 3))  # drawn last: the models without shifts draw as before
    fwd, left, right = a == FORWARD, a == TURN_LEFT, a == TURN_RIGHT
    turn = left | right
    alpha = kin.turn_angle
    # true increments: distance along the heading and sideways, then the heading change
    commanded = np.where(fwd, kin.step_length * (1 + m.dist_bias + m.dist_sd * n[:, 0]), 0.0)
    dist = np.where(cut & fwd, commanded * keep, commanded).clip(min=0.0)
    dist = dist + np.where(turn, m.turn_along_bias_m + m.turn_along_sd_m * s[:, 0], 0.0)
    side = np.where(fwd, m.lateral_bias_m + m.lateral_sd_m * s[:, 1],
                    np.where(turn, m.turn_lateral_bias_m + m.turn_lateral_sd_m * s[:, 2], 0.0))
    sign = np.where(left, 1.0, np.where(right, -1.0, 0.0))
    dtheta = sign * np.maximum(alpha * (1 + m.turn_bias) + math.radians(m.turn_sd_deg) * n[:, 1],
                               m.turn_floor * alpha)
    dtheta = dtheta + np.where(fwd, math.radians(m.heading_bias_deg) + math.radians(m.forward_heading_sd_deg) * n[:, 2],
                               0.0)
    true_poses = _integrate(dist, dtheta, side)
    # odometry: the true increments (the commanded distance where a wheel counter cannot see a cut step)
    seen = np.where(cut & fwd, commanded, dist) if m.slip_blind else dist
    odo_dist = seen * (1 + m.odo_dist_sd * n[:, 3])
    drift = (drift_sign[0] * math.radians(m.odo_drift_deg_per_m) * odo_dist
             + drift_sign[1] * m.odo_drift_deg_per_rad * np.abs(dtheta))
    odo_dtheta = dtheta * (1 + m.odo_turn_sd * n[:, 4]) + drift
    odo_side = np.zeros(T) if m.slip_blind else side * (1 + m.odo_dist_sd * n[:, 3])
    return Execution(a, true_poses, _integrate(odo_dist, odo_dtheta, odo_side))


def _truncated_normal(rng: np.random.Generator, c: float, size) -> np.ndarray:
    """Standard normals truncated to [-c, c] (SciPy's truncnorm, drawn from ``rng``)."""
    from scipy.stats import truncnorm

    return truncnorm.rvs(-c, c, size=size, random_state=rng)


def _integrate(dist: np.ndarray, dtheta: np.ndarray, side: np.ndarray | None = None) -> np.ndarray:
    """Poses (T+1, 3) from per-step distances (and sideways shifts, to the left) and heading
    changes: a step moves in the frame of the heading it starts with, then turns (as the
    lattice's dead reckoning does)."""
    theta = np.concatenate([[0.0], np.cumsum(dtheta)])
    heading = theta[:-1]
    c, s_ = np.cos(heading), np.sin(heading)
    lat = np.zeros_like(dist) if side is None else side
    xy = np.cumsum(np.column_stack([dist * c - lat * s_, dist * s_ + lat * c]), 0)
    return np.column_stack([np.concatenate([np.zeros((1, 2)), xy]), theta])


def execute_many(actions_list: Sequence, model: str | MotionModel, seed: int = 0,
                 kin: Kinematics = Kinematics()) -> list[Execution]:
    """:func:`execute` on each trajectory, trajectory ``i`` with the seed ``(seed, i)``."""
    return [execute(a, model, (seed, i), kin) for i, a in enumerate(actions_list)]


@dataclass(frozen=True)
class NoisyExecutions:
    """Noisy executions for training: a trajectory's commands executed by one of ``presets``
    (drawn uniformly), its noise scaled by ``U(levels)``, and featurised from the measured
    poses (the commands set the flags and the ``cmd:`` columns)."""

    presets: tuple[str, ...]
    levels: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self):
        for p in self.presets:
            get_model(p)
        lo, hi = self.levels
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise InputError(f"noise levels must be 0 <= lo <= hi, got {list(self.levels)}")

    def execution(self, actions, rng: np.random.Generator, kin: Kinematics = Kinematics()) -> Execution:
        """One noisy execution of ``actions``; every draw comes from ``rng``."""
        model = scaled(get_model(self.presets[int(rng.integers(len(self.presets)))]), float(rng.uniform(*self.levels)))
        return execute(actions, model, int(rng.integers(2**63)), kin)

    def features(self, actions, rng: np.random.Generator, feature_set: str = "7d",
                 kin: Kinematics = Kinematics()) -> np.ndarray:
        """Features (T, F) of one noisy execution of ``actions`` (:meth:`execution`)."""
        from ..features.motion import motion_features_from_poses

        run = self.execution(actions, rng, kin)
        return motion_features_from_poses(run.measured_poses, run.commands, feature_set, kin=kin)
