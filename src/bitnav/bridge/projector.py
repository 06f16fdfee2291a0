"""The multimodal projector of Eq. (16): Linear -> GELU -> Linear into the LM's token space.

Its input is one of the frozen encoder's outputs, chosen by ``input``:

- ``z``      -- the 128-D embedding of Eq. (12), what the paper's text says;
- ``hidden`` -- the 256-D hidden layer of the head, sigma(W_1 h-bar + b_1); the only
  reading under which the paper's W_1 in R^{1024 x 256} and its count of 4,461,568
  parameters hold (for a 4096-D model);
- ``pooled`` -- the 512-D masked mean-pool h-bar of Eq. (10);
- ``pooled_slot`` -- h-bar and, beside it, the unit vector of the encoder's heading slot
  (its 24 heading-class scores), for an encoder that has one;
- ``summary`` -- not the encoder at all: the fixed 9-D summary of
  :mod:`bitnav.features.summary` (end pose, action counts, turns, length), the baseline
  that shows what the learned memory adds. It is tied to no encoder checkpoint.

Before W_1 the input is standardised per dimension, x_hat = (x - mu) / sigma, with the
mean and standard deviation of the alignment pool. mu and sigma are fixed buffers stored
with the weights (not parameters, so the counts above are unchanged). Without them the
projector must learn to cancel the large component that all trajectories share (the
pooled GRU outputs of two random paths have cosine 0.9+), and alignment crawls.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from .._version import __version__
from ..configs import check_int, from_known_keys
from ..errors import InputError
from ..features.summary import SUMMARY_DIM
from ..io import atomic_folder, atomic_path, file_sha256, write_json

PROJECTOR_INPUTS = ("z", "hidden", "pooled", "pooled_slot", "summary")
PROJECTOR_TYPES = ("mlp2x_gelu", "linear")
WEIGHTS_NAME = "projector.safetensors"
CONFIG_NAME = "projector_config.json"


@dataclass(frozen=True)
class ProjectorConfig:
    input: str = "pooled"  # which encoder output feeds the projector (see module docstring)
    in_dim: int = 512
    hidden_dim: int = 1024  # W_1 rows of Eq. (16)
    out_dim: int = 4096  # the language model's hidden size (4096 for Qwen3-VL-8B)
    type: str = "mlp2x_gelu"
    lm_name: str = ""  # identity of the language model it was trained for
    encoder_sha256: str = ""  # digest of the encoder weights it was trained on
    encoder_config_sha256: str = ""  # digest of that encoder's configuration (bitnav.bridge.pairing)

    def __post_init__(self):
        for name, high in (("in_dim", 65536), ("hidden_dim", 65536), ("out_dim", 65536)):
            check_int("projector", name, getattr(self, name), low=1, high=high)  # before any allocation
        if self.input not in PROJECTOR_INPUTS:
            raise InputError(f"unknown projector input {self.input!r} (choose from {', '.join(PROJECTOR_INPUTS)})")
        if self.type not in PROJECTOR_TYPES:
            raise InputError(f"unknown projector type {self.type!r} (choose from {', '.join(PROJECTOR_TYPES)})")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ProjectorConfig":
        return from_known_keys(cls, d, "projector")


def build_projector(cfg: ProjectorConfig) -> nn.Module:
    """Projector factory; an unknown type is an error, never a silent default."""
    if cfg.type == "mlp2x_gelu":
        return nn.Sequential(nn.Linear(cfg.in_dim, cfg.hidden_dim), nn.GELU(), nn.Linear(cfg.hidden_dim, cfg.out_dim))
    if cfg.type == "linear":
        return nn.Linear(cfg.in_dim, cfg.out_dim)
    raise InputError(f"unknown projector type {cfg.type!r}")


class TrajectoryProjector(nn.Module):
    """e_traj = W_2 GELU(W_1 x + b_1) + b_2 (Eq. 16), x the selected encoder output."""

    def __init__(self, cfg: ProjectorConfig):
        super().__init__()
        self.config = cfg
        self.mlp = build_projector(cfg)
        self.register_buffer("input_mean", torch.zeros(cfg.in_dim))  # mu
        self.register_buffer("input_std", torch.ones(cfg.in_dim))  # sigma

    @torch.no_grad()
    def set_input_statistics(self, x: torch.Tensor, eps: float = 1e-4) -> None:
        """Fix mu and sigma from a sample of encoder outputs x (N, in_dim)."""
        if x.ndim != 2 or x.shape[1] != self.config.in_dim:
            raise InputError(f"input statistics need (N, {self.config.in_dim}) outputs, got {tuple(x.shape)}")
        x = x.double()
        self.input_mean.copy_(x.mean(0))
        self.input_std.copy_(x.std(0).clamp_min(eps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.config.in_dim:
            raise InputError(f"projector expects {self.config.in_dim}-D input ({self.config.input}), got {x.shape[-1]}-D")
        return self.mlp((x - self.input_mean) / self.input_std)  # (..., out_dim)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def save_pretrained(self, path: str | os.PathLike, extra: dict | None = None) -> Path:
        """``projector_config.json`` + ``projector.safetensors``, written as one unit."""
        path = Path(path)
        with atomic_folder(path) as tmp:
            with atomic_path(tmp / WEIGHTS_NAME) as w:
                save_file({k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}, str(w),
                          metadata={"format": "pt"})
            write_json(tmp / CONFIG_NAME, {"bitnav_version": __version__, "projector": self.config.to_dict(),
                                           "weights_sha256": file_sha256(tmp / WEIGHTS_NAME), **(extra or {})})
        return path

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike) -> "TrajectoryProjector":
        path = Path(path)
        for cand in (path, path / "best"):
            if (cand / WEIGHTS_NAME).exists() and (cand / CONFIG_NAME).exists():
                path = cand
                break
        else:
            raise InputError(f"{path}: no {CONFIG_NAME} + {WEIGHTS_NAME} here or in {path / 'best'}")
        try:
            stored = json.loads((path / CONFIG_NAME).read_text())
            cfg = ProjectorConfig.from_dict(stored["projector"])
            state = load_file(str(path / WEIGHTS_NAME))
        except (OSError, ValueError, KeyError, TypeError, SafetensorError) as e:
            raise InputError(f"{path}: not a projector folder bitnav can read ({type(e).__name__})") from None
        want = stored.get("weights_sha256")
        if isinstance(want, str) and want and file_sha256(path / WEIGHTS_NAME) != want:
            raise InputError(f"{path}: {CONFIG_NAME} and {WEIGHTS_NAME} are from different saves (weights digest differs)")
        proj = cls(cfg)
        expected = proj.state_dict()
        if set(state) != set(expected) or any(state[k].shape != expected[k].shape for k in expected):
            raise InputError(f"{path}: projector weights do not match {CONFIG_NAME}")
        bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
        if bad:
            raise InputError(f"{path / WEIGHTS_NAME}: {bad[0]} holds NaN or infinite values")
        proj.load_state_dict(state)
        return proj


def projector_for(encoder_cfg, input: str, lm_hidden: int, lm_name: str, hidden_dim: int = 1024,
                  encoder_sha256: str = "", type: str = "mlp2x_gelu",
                  encoder_config_sha256: str = "") -> TrajectoryProjector:
    """A fresh projector wired between an encoder config and a language model."""
    if input not in PROJECTOR_INPUTS:
        raise InputError(f"unknown projector input {input!r} (choose from {', '.join(PROJECTOR_INPUTS)})")
    return TrajectoryProjector(ProjectorConfig(input=input, in_dim=input_dim(encoder_cfg, input), hidden_dim=hidden_dim,
                                               out_dim=lm_hidden, lm_name=lm_name,
                                               encoder_sha256="" if input == "summary" else encoder_sha256, type=type,
                                               encoder_config_sha256="" if input == "summary" else encoder_config_sha256))


def input_dim(encoder_cfg, input: str) -> int:
    """Size of a projector input: an encoder output, or the fixed summary vector."""
    return SUMMARY_DIM if input == "summary" else encoder_cfg.output_dim(input)


def check_compatible(projector: TrajectoryProjector, encoder_cfg, lm_hidden: int, lm_name: str,
                     encoder_sha256: str | None = None) -> None:
    """Raise :class:`InputError` when a projector was built for another encoder or model."""
    cfg = projector.config
    if cfg.out_dim != lm_hidden:
        raise InputError(f"projector outputs {cfg.out_dim}-D tokens for {cfg.lm_name or 'another model'}, "
                         f"but {lm_name} has hidden size {lm_hidden}")
    if cfg.lm_name and lm_name and cfg.lm_name != lm_name:
        raise InputError(f"projector was trained for language model {cfg.lm_name!r}, not {lm_name!r}")
    if cfg.in_dim != input_dim(encoder_cfg, cfg.input):
        raise InputError(f"projector takes {cfg.in_dim}-D {cfg.input!r} input, the encoder gives "
                         f"{input_dim(encoder_cfg, cfg.input)}-D")
    if encoder_sha256 and cfg.encoder_sha256 and cfg.encoder_sha256 != encoder_sha256:
        raise InputError("projector was trained on a different encoder checkpoint (weights digest differs)")
