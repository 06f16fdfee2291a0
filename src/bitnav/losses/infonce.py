"""Multi-positive InfoNCE, Eq. (13)-(15).

For anchor i with positives P(i) = {j != i : y_j = y_i}:

    L_i = -1/|P(i)| * sum_{j in P(i)} log( exp(S_ij) / sum_{k != i} exp(S_ik) ),  S = z z^T / tau

and the loss is the mean of L_i over anchors. An anchor without any positive (a group
with one member in the batch) has no term to average; it is left out of the mean, and
the count of anchors used is returned, so a caller can see it happened.
"""

from __future__ import annotations

import torch
from torch import nn


def multi_positive_infonce(z: torch.Tensor, group_id: torch.Tensor, tau: float = 0.07) -> dict[str, torch.Tensor]:
    """Loss of Eq. (15) and its pieces.

    Args:
        z: (B, D) L2-normalised embeddings.
        group_id: (B,) group label y of each row.
        tau: temperature of Eq. (13).
    Returns:
        dict with ``loss`` (scalar), ``per_anchor`` (B,) with NaN where an anchor has no
        positive, and ``n_anchors`` (anchors with at least one positive).
    """
    B = z.shape[0]
    S = (z @ z.T) / tau  # (B, B) scaled cosine similarity, Eq. (13)
    logits_mask = ~torch.eye(B, dtype=torch.bool, device=z.device)  # k != i
    pos_mask = (group_id[:, None] == group_id[None, :]) & logits_mask  # P(i)
    # log of the full non-self denominator, stably: the diagonal gets -inf before logsumexp
    log_denom = torch.logsumexp(S.masked_fill(~logits_mask, float("-inf")), dim=1, keepdim=True)  # (B, 1)
    log_prob = S - log_denom  # (B, B)
    n_pos = pos_mask.sum(1)  # (B,)
    mean_log_prob_pos = (log_prob * pos_mask).sum(1) / n_pos.clamp(min=1)  # average over P(i)
    has_pos = n_pos > 0
    per_anchor = torch.where(has_pos, -mean_log_prob_pos, torch.full_like(mean_log_prob_pos, float("nan")))
    if not has_pos.any():
        raise ValueError("no anchor in the batch has a positive: every group has a single member")
    loss = per_anchor[has_pos].mean()  # Eq. (15) over anchors with positives
    return {"loss": loss, "per_anchor": per_anchor, "n_anchors": has_pos.sum()}


class MultiPositiveInfoNCE(nn.Module):
    """Module form of :func:`multi_positive_infonce`; returns ``{"infonce": loss}`` for the loop."""

    def __init__(self, tau: float = 0.07):
        super().__init__()
        self.tau = tau

    def forward(self, z: torch.Tensor, group_id: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"infonce": multi_positive_infonce(z, group_id, self.tau)["loss"]}
