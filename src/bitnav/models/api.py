"""One-call embedding of many trajectories with a saved encoder."""

from __future__ import annotations

import os

import numpy as np

from ..data.trajectories import read_trajectories
from .encoder import TrajectoryEncoder


def embed(checkpoint, trajectories, output: str = "z") -> np.ndarray:
    """Embed trajectories in one call.

    Args:
        checkpoint: a run folder or a saved encoder folder.
        trajectories: a list of action lists, or a path to a group file / JSON-lines file.
        output: ``z`` (L2-normalised embedding), ``hidden`` or ``pooled``.
    Returns:
        float32 array (N, D), rows in input order.
    """
    if isinstance(trajectories, (str, os.PathLike)):
        trajectories = read_trajectories(trajectories)
    return TrajectoryEncoder.from_pretrained(checkpoint).embed_actions(list(trajectories), output=output)
