"""Sec. III-D: the multi-positive InfoNCE objective, and an auxiliary summary read-out."""

from .infonce import MultiPositiveInfoNCE, multi_positive_infonce
from .summary import SUMMARY_TARGETS, summary_regression_loss, summary_targets

__all__ = ["MultiPositiveInfoNCE", "SUMMARY_TARGETS", "multi_positive_infonce", "summary_regression_loss",
           "summary_targets"]
