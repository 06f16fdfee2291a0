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
