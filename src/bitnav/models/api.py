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


# The shipped models live in the repository's models/ folder. ``default`` is the memory
# encoder chosen on the cross-source benchmark (docs/encoder.md); ``projector_encoder`` is
# the encoder the shipped projector was aligned to (a projector is tied to one encoder's
# weights): since session 7 the default encoder itself. Since session 20 the default is the
# causal GRU trained with the wider range of follower executions and its projector; the
# earlier pairs stay in models/ with their results in docs/qa/gru_pair/ (the causal GRU of
# sessions 7-19, still ``gru``, which the shipped navigators read) and docs/qa/first_pair/.
# ``bigru`` (the paper's BITE) is since session 27 the Bi-GRU started from the session-20 default
# GRU; the first Bi-GRU, models/bite_r2r_7d, stays in models/ as the first projector's pair.
# Since session 35 the default is the session-20 GRU fine-tuned with the route teacher (the first
# encoder at 0.97 cross-source on every follower setting), with its projector realigned; the
# session-20 pair stays in models/ (docs/qa/route_pair/).
SHIPPED = {"default": "bite_r2r_7d_gru_route", "bigru": "bite_r2r_7d_bigru_from_gru", "gru": "bite_r2r_7d_gru",
           "projector": "projector_smollm2_route", "projector_encoder": "bite_r2r_7d_gru_route",
           "summary_projector": "projector_smollm2_summary"}


def shipped_model(name: str) -> Path:
    """Folder of a shipped model (a key of ``SHIPPED`` or a folder name under models/): the
    checkout's ``models/`` when bitnav runs from one, else ``./models``."""
    folder = SHIPPED.get(name, name)
    repo = Path(__file__).resolve().parents[3] / "models" / folder
    return repo if repo.exists() else Path("models") / folder
