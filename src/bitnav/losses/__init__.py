"""Sec. III-D: the multi-positive InfoNCE objective, an auxiliary summary read-out, and
distillation from a teacher encoder's batch neighbourhoods."""

from .distill import similarity_distillation
from .infonce import MultiPositiveInfoNCE, multi_positive_infonce
from .summary import SUMMARY_TARGETS, summary_regression_loss, summary_targets

__all__ = ["MultiPositiveInfoNCE", "SUMMARY_TARGETS", "multi_positive_infonce", "similarity_distillation",
           "summary_regression_loss", "summary_targets"]
