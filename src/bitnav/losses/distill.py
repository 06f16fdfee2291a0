"""Similarity-distribution distillation: a student encoder learns a teacher's neighbourhoods.

Each anchor i of a batch of B embeddings gets a distribution over the other rows, from the
teacher's and from the student's cosine similarities at one temperature tau:

    p_ij = exp(t_i . t_j / tau) / sum_{k != i} exp(t_i . t_k / tau),   q_ij likewise from s

    L = 1/B sum_i KL(p_i || q_i) = 1/B sum_i sum_{j != i} p_ij (log p_ij - log q_ij)

It is zero when the student ranks every row as the teacher does, at the same sharpness. Beside
Eq. (15) it moves the student towards the teacher's neighbourhoods on the same batch
(the negatives included, which InfoNCE only pushes away), so one encoder family can inherit
another's real-execution behaviour (here, a Bi-GRU from the causal GRU). The idea follows the
self-supervised distillation of SEED (Fang et al., ICLR 2021) and CompRess (Abbasi
Koohpayegani et al., NeurIPS 2020), computed within the batch rather than against a queue.

The teacher's row distribution may come from any pairwise score instead of embeddings
(:func:`distribution_distillation`): training option ``route_weight`` uses the routes'
dynamic time warping, p_ij proportional to exp(-DTW(i, j) / sigma) (features/route.py).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def distribution_distillation(student: torch.Tensor, teacher_logits: torch.Tensor, tau: float) -> torch.Tensor:
    """Mean over anchors of KL(softmax of the teacher's logits || the student's row
    distribution at ``tau``), self-pairs excluded.

    Args:
        student: (B, D) L2-normalised embeddings (gradients flow).
        teacher_logits: (B, B) the teacher's scores of every pair (fixed; the diagonal is ignored).
        tau: temperature of the student's distribution.
    """
    B = student.shape[0]
    if teacher_logits.shape != (B, B):
        raise ValueError(f"teacher logits of shape {tuple(teacher_logits.shape)} for {B} student rows")
    if B < 2:
        raise ValueError("distillation needs at least two rows (each anchor's distribution is over the others)")
    off = ~torch.eye(B, dtype=torch.bool, device=student.device)
    s = (student @ student.T / tau)[off].view(B, B - 1)
    t = teacher_logits.detach().to(s.dtype)[off].view(B, B - 1)
    return F.kl_div(F.log_softmax(s, dim=1), F.log_softmax(t, dim=1), reduction="batchmean", log_target=True)


def route_distillation(student: torch.Tensor, route_dtw: torch.Tensor, tau: float, sigma: float) -> torch.Tensor:
    """:func:`distribution_distillation` towards the routes' neighbourhoods: teacher logits
    -DTW / ``sigma`` (``route_dtw``: (B, B) metres)."""
    return distribution_distillation(student, -route_dtw / sigma, tau)


def similarity_distillation(student: torch.Tensor, teacher: torch.Tensor, tau: float) -> torch.Tensor:
    """Mean over anchors of KL(teacher's row distribution || student's), self-pairs excluded.

    Args:
        student: (B, D) L2-normalised student embeddings (gradients flow).
        teacher: (B, D') L2-normalised teacher embeddings (treated as fixed; D' may differ).
        tau: temperature of both distributions.
    """
    if teacher.shape[0] != student.shape[0]:
        raise ValueError(f"student and teacher rows differ: {student.shape[0]} against {teacher.shape[0]}")
    t = teacher.detach()
    return distribution_distillation(student, t @ t.T / tau, tau)
