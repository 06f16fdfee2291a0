"""Sec. III-A: the action alphabet and the motion features m_t."""

from .actions import (
    ACTION_NAMES,
    FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    Kinematics,
    parse_action,
    parse_actions,
)
from .motion import (
    FEATURE_COLUMNS,
    FEATURE_SETS,
    feature_dim,
    integrate_actions,
    motion_features,
    motion_features_from_poses,
    motion_features_ragged,
)

__all__ = [
    "ACTION_NAMES", "FORWARD", "STOP", "TURN_LEFT", "TURN_RIGHT", "Kinematics",
    "parse_action", "parse_actions", "FEATURE_COLUMNS", "FEATURE_SETS", "feature_dim",
    "integrate_actions", "motion_features", "motion_features_from_poses",
    "motion_features_ragged",
]
