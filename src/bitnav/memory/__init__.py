"""Sec. III-E: the streaming trajectory memory."""

from .streaming import TrajectoryMemory

__all__ = ["TrajectoryMemory"]
