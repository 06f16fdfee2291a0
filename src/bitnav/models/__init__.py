"""Sec. III-C: BITE and the ablation encoders of Fig. 3."""

from .config import ARCHS, EncoderConfig
from .encoder import EncoderOutput, TrajectoryEncoder

__all__ = ["ARCHS", "EncoderConfig", "EncoderOutput", "TrajectoryEncoder"]
