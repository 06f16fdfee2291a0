"""An auxiliary objective beside Eq. (15): the path's summary read linearly from z.

InfoNCE only asks that executions of one path embed together; nothing in it asks z to keep
the numbers a navigator later needs from its memory (where it ends, which way it faces, what
it did most). This term asks a linear read-out ``A z + b`` to give the trajectory's summary

    s = [c_x(T) / 4 m, c_y(T) / 4 m, sin theta(T), cos theta(T), share forward, share left, share right]

and adds ``w * mean squared error`` to the loss. The read-out is trained with the encoder
and thrown away after training; z stays L2-normalised. The targets come from the 7-D
features themselves (last valid row, and the means of the step flags over valid steps), so
the data needs nothing new.
"""

from __future__ import annotations

import torch

POSITION_SCALE_M = 4.0  # R2R paths end within about 10 m of the start; this keeps targets near unit size
SUMMARY_TARGETS = ("end_x", "end_y", "sin_theta", "cos_theta", "share_forward", "share_left", "share_right")
# what a read-out may be asked for: everything, or the end pose alone (which every execution
# of a path shares, unlike the action shares; TrainConfig.summary_targets)
SUMMARY_TARGET_SETS = {"all": SUMMARY_TARGETS, "end_pose": SUMMARY_TARGETS[:4]}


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
