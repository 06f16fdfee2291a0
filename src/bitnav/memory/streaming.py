"""Streaming trajectory memory: step it once per decision, read the memory vector any time.

Two modes:

- ``exact`` (any architecture): after step t the memory equals the batch encoding of the
  prefix 1..t. A bidirectional GRU must re-read the prefix at every step, because its
  backward direction starts from the newest step; what can be cached is cached: the
  motion features (one O(1) update per step) and the first layer's forward direction
  (one recurrent step per step). The other three directional passes re-run over t steps.
- ``incremental`` (causal ``gru`` and ``lstm`` encoders): per-layer recurrent states and a
  running sum of the top layer's outputs give the masked mean-pool in O(1) per step, so
  the cost of a step does not grow with t. The result is again exactly the batch
  encoding of the prefix.

Steps are actions (ids or names) or measured poses ``(x, y, theta)`` from odometry; with a
pose, an optional action sets the flags, otherwise they are inferred from the motion as in
:func:`bitnav.features.motion_features_from_poses`.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import InputError
from ..features.actions import FORWARD, TURN_LEFT, TURN_RIGHT, parse_action
from ..features.motion import FEATURE_SETS
from ..models.backends_util import head_outputs
from ..models.encoder import EncoderOutput, TrajectoryEncoder

MODES = ("exact", "incremental")


class TrajectoryMemory:
    def __init__(self, encoder: TrajectoryEncoder, mode: str | None = None,
                 move_eps: float = 0.02, turn_eps_deg: float = 1.0):
        """
        Args:
            encoder: a trained encoder (put in eval mode; its weights are not changed).
            mode: ``exact`` or ``incremental``; default incremental for causal encoders
                (gru, lstm) and exact otherwise.
        """
        arch = encoder.config.arch
        mode = mode or ("incremental" if arch in ("gru", "lstm") else "exact")
        if mode not in MODES:
            raise InputError(f"unknown memory mode {mode!r} (choose exact or incremental)")
        if mode == "incremental" and arch not in ("gru", "lstm"):
            raise InputError(f"incremental mode needs a causal encoder (gru or lstm), not {arch!r}")
        self.encoder = encoder.eval()
        self.mode = mode
        self.columns = FEATURE_SETS[encoder.config.feature_set]
        self.kin = encoder.kinematics
        self.move_eps, self.turn_eps = move_eps, math.radians(turn_eps_deg)
        self.reset()

    # ---------------------------------------------------------------- state
    def reset(self, start_pose=None) -> None:
        """Forget the trajectory. ``start_pose`` (x, y, theta) anchors pose steps."""
        self.t = 0
        self._k = 0  # heading in turn units (action steps)
        self._c = np.zeros(2)
        self._theta = 0.0
        self._pose0 = None if start_pose is None else np.asarray(start_pose, dtype=np.float64)
        self._last_raw_theta = None if start_pose is None else float(start_pose[2])
        self._rows: list[np.ndarray] = []
        self._h = None  # incremental: recurrent state; exact bigru: layer-1 forward state
        self._fwd1: list[torch.Tensor] = []  # exact bigru: cached layer-1 forward outputs
        self._sum = None  # incremental: running sum of top-layer outputs
        self._cache: EncoderOutput | None = None

    def _row(self, c, theta, d_theta, f_fwd, f_turn, delta_x) -> np.ndarray:
        values = {"c_x": c[0], "c_y": c[1], "sin_theta": math.sin(theta), "cos_theta": math.cos(theta),
                  "d_theta": d_theta, "f_fwd": f_fwd, "f_turn": f_turn, "delta_x": delta_x}
        return np.array([values[name] for name in self.columns], dtype=np.float32)

    def step(self, action=None, pose=None) -> None:
        """Advance by one decision step: an action, or a measured pose (x, y, theta)."""
        if pose is None and action is None:
            raise InputError("step() needs an action or a pose")
        a = None if action is None else parse_action(action)
        if pose is None:
            d_k = 1 if a == TURN_LEFT else (-1 if a == TURN_RIGHT else 0)
            self._k += d_k
            theta = self._k * self.kin.turn_angle
            delta = self.kin.step_length if a == FORWARD else 0.0
            self._c = self._c + delta * np.array([math.cos(theta), math.sin(theta)])
            row = self._row(self._c, theta, d_k * self.kin.turn_angle, float(a == FORWARD),
                            float(a in (TURN_LEFT, TURN_RIGHT)), delta)
        else:
            row = self._pose_row(pose, a)
        self._rows.append(row)
        self.t += 1
        self._cache = None
        x_t = torch.from_numpy(row)[None, None]  # (1, 1, F)
        with torch.no_grad():
            if self.mode == "incremental":
                out, self._h = self.encoder.backbone.rnn(x_t, self._h)  # (1, 1, H), O(1) per step
                self._sum = out[0, 0] if self._sum is None else self._sum + out[0, 0]
            elif self.encoder.config.arch == "bigru":
                out, self._h = self.encoder.backbone.layers[0]["fwd"](x_t, self._h)
                self._fwd1.append(out[0, 0])

    def _pose_row(self, pose, a) -> np.ndarray:
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise InputError(f"a pose must be three finite numbers (x, y, theta), got {pose!r}")
        if self._pose0 is None:
            raise InputError("pose steps need reset(start_pose=(x, y, theta)) first")
        d_raw = p[2] - self._last_raw_theta
        d_theta = (d_raw + math.pi) % (2 * math.pi) - math.pi  # the same step as np.unwrap
        self._last_raw_theta = float(p[2])
        self._theta += d_theta
        th0 = self._pose0[2]
        rel = p[:2] - self._pose0[:2]
        c = np.array([math.cos(th0) * rel[0] + math.sin(th0) * rel[1], -math.sin(th0) * rel[0] + math.cos(th0) * rel[1]])
        step = c - self._c
        self._c = c
        delta_x = step[0] * math.cos(self._theta) + step[1] * math.sin(self._theta)
        if a is not None:
            f_fwd, f_turn = float(a == FORWARD), float(a in (TURN_LEFT, TURN_RIGHT))
        else:
            f_fwd, f_turn = float(np.linalg.norm(step) > self.move_eps), float(abs(d_theta) > self.turn_eps)
        return self._row(c, self._theta, d_theta, f_fwd, f_turn, delta_x)

    # ---------------------------------------------------------------- read-out
    @torch.no_grad()
    def outputs(self) -> EncoderOutput:
        """Encoder outputs for the trajectory so far, each with a batch dimension of 1."""
        if self.t == 0:
            raise InputError("the memory is empty: step() at least once first")
        if self._cache is not None:
            return self._cache
        enc = self.encoder
        if self.mode == "incremental":
            out = head_outputs(enc, (self._sum / self.t)[None])
        elif enc.config.arch == "bigru":
            out = self._bigru_exact()
        else:
            x = torch.from_numpy(np.stack(self._rows))[None]  # (1, t, F)
            out = enc(x, torch.tensor([self.t]))
        self._cache = out
        return out

    def _bigru_exact(self) -> EncoderOutput:
        layers = self.encoder.backbone.layers
        x = torch.from_numpy(np.stack(self._rows))[None]  # (1, t, F)
        h_fwd = torch.stack(self._fwd1)[None]  # (1, t, H), cached
        h_bwd, _ = layers[0]["bwd"](x.flip(1))  # a single unpadded row: reversal is a flip
        h = torch.cat([h_fwd, h_bwd.flip(1)], dim=-1)  # (1, t, 2H)
        for layer in layers[1:]:
            f, _ = layer["fwd"](h)
            b, _ = layer["bwd"](h.flip(1))
            h = torch.cat([f, b.flip(1)], dim=-1)
        return head_outputs(self.encoder, h.mean(1))

    def embedding(self, output: str = "z") -> torch.Tensor:
        """The memory vector: ``z`` (default), ``hidden`` or ``pooled``; shape (D,)."""
        out = self.outputs()
        if output not in ("z", "u", "hidden", "pooled"):
            raise InputError(f"unknown memory output {output!r}")
        return getattr(out, output)[0]
