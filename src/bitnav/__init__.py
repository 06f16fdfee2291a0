"""BIT-Nav: brain-inspired trajectory memory for embodied navigation.

The package mirrors the paper's method section:

- :mod:`bitnav.features`  -- action alphabet and motion features (Sec. III-A)
- :mod:`bitnav.data`      -- VLN-CE episodes, waypoint follower, augmented groups (Sec. III-B)
- :mod:`bitnav.models`    -- BITE and the ablation encoders (Sec. III-C)
- :mod:`bitnav.losses`    -- multi-positive InfoNCE (Sec. III-D)
- :mod:`bitnav.training`  -- group-aware sampler and the training loop
- :mod:`bitnav.evaluation`-- Recall@K retrieval, probes, ablations (Sec. IV-A/B)
- :mod:`bitnav.memory`    -- streaming trajectory memory (Sec. III-E)
- :mod:`bitnav.bridge`    -- projector and token injection into a language model (Sec. III-E)
"""

__version__ = "0.1.0"


def embed(checkpoint, trajectories, output: str = "z"):
    """Embed trajectories in one call.

    Args:
        checkpoint: a run folder or a saved encoder folder.
        trajectories: a list of action lists, or a path to a group file / JSON-lines file.
        output: ``z`` (L2-normalised embedding), ``hidden`` or ``pooled``.
    Returns:
        float32 array (N, D), rows in input order.
    """
    import os

    from .data.trajectories import read_trajectories
    from .models.encoder import TrajectoryEncoder

    if isinstance(trajectories, (str, os.PathLike)):
        trajectories = read_trajectories(trajectories)
    return TrajectoryEncoder.from_pretrained(checkpoint).embed_actions(list(trajectories), output=output)
