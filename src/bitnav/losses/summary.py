"""An auxiliary objective beside Eq. (15): the path's summary read linearly from z.

InfoNCE only asks that executions of one path embed together; nothing in it asks z to keep
the numbers a navigator later needs from its memory (where it ends, which way it faces, what
it did most). This term asks a linear read-out ``A z + b`` to give the trajectory's summary

    s = [c_x(T) / 4 m, c_y(T) / 4 m, sin theta(T), cos theta(T), share forward, share left, share right]

and adds ``w * mean squared error`` to the loss. The read-out is trained with the encoder
and thrown away after training; z stays L2-normalised. The targets come from the 7-D
features themselves (last valid row, and the means of the step flags over valid steps), so
the data needs nothing new.

A third target set, ``heading_class``, asks a 24-way linear read-out for the end heading as
a class (the net number of 15-degree turns, modulo a full circle) under cross-entropy. Q1's
``same`` and ``behind`` are single classes of it, which a regression on sin and cos blurs
into their neighbours.
"""

from __future__ import annotations

import torch

POSITION_SCALE_M = 4.0  # R2R paths end within about 10 m of the start; this keeps targets near unit size
SUMMARY_TARGETS = ("end_x", "end_y", "sin_theta", "cos_theta", "share_forward", "share_left", "share_right")
# what a read-out may be asked for: everything, or the end pose alone (which every execution
# of a path shares, unlike the action shares; TrainConfig.summary_targets)
SUMMARY_TARGET_SETS = {"all": SUMMARY_TARGETS, "end_pose": SUMMARY_TARGETS[:4], "heading_class": ("heading",)}
HEADING_CLASSES = 24  # 360 / 15: R2R's turn actions make a circle in 24
# z is a unit vector, so a plain linear read-out gives logits of about its weights' size, which
# grow at the encoder's small learning rate (cross-entropy sat at log 24 for 360 steps at lr
# 3e-4); the logits are scaled as a cosine classifier's are
HEADING_LOGIT_SCALE = 16.0


class SlotScores(torch.nn.Module):
    """The read-out of an encoder's heading slot: the slot's unit vector is itself the 24
    class scores (logits ``HEADING_LOGIT_SCALE * v / |v|``), so nothing is learnt here and a
    fine-tune that continues from a slot needs no read-out of its own."""

    out_features = HEADING_CLASSES

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return v


def readout_width(targets: str) -> int:
    """Output size of the read-out for a target set (``TrainConfig.summary_targets``)."""
    return HEADING_CLASSES if targets == "heading_class" else len(SUMMARY_TARGET_SETS[targets])


def summary_targets(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Targets (B, 7) from padded 7-D features ``x`` (B, T, 7) with valid ``lengths`` (B,).

    Columns of ``x`` are those of ``FEATURE_SETS["7d"]``: c_x, c_y, sin, cos, d_theta, f_fwd, f_turn.
    """
    lengths = lengths.to(x.device)
    last = x[torch.arange(x.shape[0], device=x.device), lengths - 1]  # (B, 7): the final row
    mask = (torch.arange(x.shape[1], device=x.device)[None, :] < lengths[:, None]).to(x.dtype)  # (B, T)
    n = lengths.to(x.dtype)
    share = lambda flag: (flag * mask).sum(1) / n  # noqa: E731
    d_theta = x[..., 4]
    return torch.stack([last[:, 0] / POSITION_SCALE_M, last[:, 1] / POSITION_SCALE_M, last[:, 2], last[:, 3],
                        share(x[..., 5]), share((d_theta > 0).to(x.dtype)), share((d_theta < 0).to(x.dtype))], dim=1)


def summary_regression_loss(readout: torch.nn.Module, z: torch.Tensor, x: torch.Tensor,
                            lengths: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the linear read-out of z against :func:`summary_targets`, or
    against their first ``readout.out_features`` columns (the end pose, for a 4-wide one)."""
    target = summary_targets(x.float(), lengths)
    return torch.nn.functional.mse_loss(readout(z), target[:, : readout.out_features])


def heading_classes(x: torch.Tensor, lengths: torch.Tensor, n: int = HEADING_CLASSES) -> torch.Tensor:
    """The end heading of each trajectory as a class in 0..n-1 (B,): the angle of the last
    valid row's (sin, cos), in units of 360/n degrees, rounded (0 = the start heading)."""
    lengths = lengths.to(x.device)
    last = x[torch.arange(x.shape[0], device=x.device), lengths - 1]
    theta = torch.atan2(last[:, 2], last[:, 3])
    return torch.round(theta / (2 * torch.pi / n)).long() % n


def summary_readout_loss(targets: str, readout: torch.nn.Module, z: torch.Tensor, x: torch.Tensor,
                         lengths: torch.Tensor) -> torch.Tensor:
    """The read-out's loss for a target set: cross-entropy over the end-heading classes for
    ``heading_class`` (logits ``HEADING_LOGIT_SCALE * (A z + b)``), else
    :func:`summary_regression_loss`."""
    if targets == "heading_class":
        return torch.nn.functional.cross_entropy(HEADING_LOGIT_SCALE * readout(z),
                                                 heading_classes(x.float(), lengths, readout.out_features))
    return summary_regression_loss(readout, z, x, lengths)
