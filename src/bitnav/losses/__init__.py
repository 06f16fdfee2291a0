"""Sec. III-D: the multi-positive InfoNCE objective."""

from .infonce import MultiPositiveInfoNCE, multi_positive_infonce

__all__ = ["MultiPositiveInfoNCE", "multi_positive_infonce"]
