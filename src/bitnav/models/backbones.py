"""Sequence backbones: per-step outputs (B, T, pooled_dim) that padding never changes.

The Bi-GRU runs each direction as a one-way ``nn.GRU`` over the padded batch; the
backward direction reads every sequence reversed within its own length. That gives the
same numbers as a packed bidirectional ``nn.GRU`` (tests/test_encoder.py checks it) at
a lower cost on CPU, where packed sequences run slowly.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import EncoderConfig


def reverse_within_length(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Reverse the first ``lengths[b]`` steps of each row of ``x`` (B, T, C); padding stays put.

    The map is its own inverse, so the same call undoes it.
    """
    B, T = x.shape[:2]
    t = torch.arange(T, device=x.device).expand(B, T)  # (B, T)
    idx = lengths.to(x.device)[:, None] - 1 - t
    idx = torch.where(idx >= 0, idx, t)
    return x.gather(1, idx[..., None].expand_as(x))


class BiGRU(nn.Module):
    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.layers = nn.ModuleList()
        in_dim = cfg.input_dim
        for _ in range(cfg.num_layers):
            self.layers.append(nn.ModuleDict({
                "fwd": nn.GRU(in_dim, cfg.hidden_size, batch_first=True),
                "bwd": nn.GRU(in_dim, cfg.hidden_size, batch_first=True),
            }))
            in_dim = 2 * cfg.hidden_size
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            if i > 0:
                x = self.dropout(x)
            h_fwd, _ = layer["fwd"](x)  # (B, T, H)
            h_bwd, _ = layer["bwd"](reverse_within_length(x, lengths))  # (B, T, H), reversed time
            x = torch.cat([h_fwd, reverse_within_length(h_bwd, lengths)], dim=-1)  # (B, T, 2H), Eq. (9)
        return x

    def to_torch_gru(self) -> nn.GRU:
        """The same weights in one bidirectional ``nn.GRU`` (for checks and export)."""
        first = self.layers[0]["fwd"]
        gru = nn.GRU(first.input_size, first.hidden_size, num_layers=len(self.layers),
                     bidirectional=True, batch_first=True)
        with torch.no_grad():
            for i, layer in enumerate(self.layers):
                for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                    getattr(gru, f"{name}_l{i}").copy_(getattr(layer["fwd"], f"{name}_l0"))
                    getattr(gru, f"{name}_l{i}_reverse").copy_(getattr(layer["bwd"], f"{name}_l0"))
        return gru


class Recurrent(nn.Module):
    """One-way GRU or LSTM: causal, so trailing padding cannot reach valid steps."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        cls = nn.GRU if cfg.arch == "gru" else nn.LSTM
        self.rnn = cls(cfg.input_dim, cfg.hidden_size, num_layers=cfg.num_layers, batch_first=True,
                       dropout=cfg.dropout if cfg.num_layers > 1 else 0.0)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        out, _ = self.rnn(x)  # (B, T, H)
        return out


class SinusoidalPositions(nn.Module):
    def __init__(self, d_model: int, max_len: int):
        super().__init__()
        pos = torch.arange(max_len, dtype=torch.float32)[:, None]
        div = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
        pe = torch.zeros(max_len, d_model)
        pe[:, 0::2] = torch.sin(pos * div)
        pe[:, 1::2] = torch.cos(pos * div)
        self.register_buffer("pe", pe, persistent=False)  # (max_len, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.pe[: x.shape[1]].to(x.dtype)


class Transformer(nn.Module):
    """Transformer encoder with sinusoidal positions and a key padding mask."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.inp = nn.Linear(cfg.input_dim, cfg.d_model)
        self.pos = SinusoidalPositions(cfg.d_model, cfg.max_len)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.nhead, cfg.dim_feedforward, cfg.dropout,
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
        self.max_len = cfg.max_len

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        T = x.shape[1]
        pad = torch.arange(T, device=x.device)[None, :] >= lengths.to(x.device)[:, None]  # (B, T) True = padding
        return self.encoder(self.pos(self.inp(x)), src_key_padding_mask=pad)  # (B, T, d_model)


def build_backbone(cfg: EncoderConfig) -> nn.Module:
    if cfg.arch == "bigru":
        return BiGRU(cfg)
    if cfg.arch in ("gru", "lstm"):
        return Recurrent(cfg)
    return Transformer(cfg)
