"""One-call embedding of many trajectories with a saved encoder."""

from __future__ import annotations

import os
from pathlib import Path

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


# The shipped set: every folder under the repository's models/ is named here, and nothing
# else is (tests/test_shipped_models.py checks both ways; models/README.md lists what left and
# the commit that restores it). Every memory-token part is trained on or aligned to ``default``.
SHIPPED = {
    "default": "bite_r2r_7d_gru_route",          # the memory encoder: causal GRU, O(1) a step
    "bigru": "bite_r2r_7d_bigru_from_gru",       # the paper's Bi-GRU BITE (exact memory)
    "projector": "projector_smollm2_route",      # QA projector into SmolLM2, aligned to ``default``
    "summary_projector": "projector_smollm2_summary",  # the fixed summary-token baseline
    "robot": "bite_r2r_7d_cmd_robot",            # the memory on a robot: measured poses and commands (7d_cmd)
    "robot_projector": "projector_smollm2_robot",  # QA projector into SmolLM2, aligned to ``robot``
    # the navigators of `bitnav eval nav`, in table order
    "nav_bite": "nav_smollm2_bite_route",        # on ``default``
    "nav_summary": "nav_smollm2_summary_two_stage",
    "nav_no_history": "nav_smollm2_no_history_long",
    "nav_text_history": "nav_smollm2_text_history_long",
    "nav_bite_only": "nav_smollm2_bite_only_route",  # on ``default``
}
SHIPPED["projector_encoder"] = SHIPPED["default"]  # the encoder the shipped projector was aligned to
NAV_MODELS = tuple(v for k, v in SHIPPED.items() if k.startswith("nav_"))
# The navigator and decision rule that do best in the free-space closed loop of `bitnav eval nav`
# (docs/nav/closed60/): what examples/navigate.py runs by default
CLOSED_LOOP_BEST = ("nav_no_history", "argmax")


def shipped_model(name: str) -> Path:
    """Folder of a shipped model (a key of ``SHIPPED`` or a folder name under models/): the
    checkout's ``models/`` when bitnav runs from one, else ``./models``."""
    folder = SHIPPED.get(name, name)
    repo = Path(__file__).resolve().parents[3] / "models" / folder
    return repo if repo.exists() else Path("models") / folder
