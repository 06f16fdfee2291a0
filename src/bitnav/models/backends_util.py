"""Shared tail of the encoder: head and normalisation on a pooled vector."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .encoder import EncoderOutput


def head_outputs(encoder, pooled: torch.Tensor) -> EncoderOutput:
    """Eq. (11)-(12) on an already pooled h-bar (B, pooled_dim)."""
    hidden = torch.relu(encoder.head[0](pooled))  # (B, head_hidden)
    u = encoder.head[2](hidden)  # (B, embed_dim)
    return EncoderOutput(z=F.normalize(u, dim=-1), u=u, hidden=hidden, pooled=pooled)
