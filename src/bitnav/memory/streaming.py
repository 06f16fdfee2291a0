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

The batch-1 GRU recurrences of both modes run in :mod:`bitnav.memory.kernels`: fused numba
kernels when numba is installed, else NumPy (the reference; ``backend="numpy"`` forces it).
Both cost a fraction of ``nn.GRU``'s per-step dispatch.

Cost of the exact Bi-GRU mode: a read re-runs three recurrences over all t steps (layer 1
backward, layer 2 both ways), so it is linear in t: about 3 t matrix-vector products of
768 x 256 at the default size (docs/speed.md has the measured times). The input
projections that depend only on cached values are kept per step. The backward states of a
trained Bi-GRU do not forget the newest steps (their change after one more step stays near
0.03 three hundred steps back), so no window can be cut off without losing exactness;
``window=N`` bounds the cost anyway, by re-encoding only the last N steps (see
:class:`TrajectoryMemory`). Past :data:`LONG_EXACT` steps without a window the memory logs
its cost once.

Steps are actions (ids or names) or measured poses ``(x, y, theta)`` from odometry; with a
pose, an optional action sets the flags, otherwise they are inferred from the motion as in
:func:`bitnav.features.motion_features_from_poses`.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import torch
from tqdm.auto import tqdm

from ..errors import InputError
from ..features.actions import FORWARD, TURN_LEFT, TURN_RIGHT, parse_action
from ..features.motion import FEATURE_SETS, feature_row, needs_commands
from ..models.encoder import EncoderOutput, TrajectoryEncoder
from .kernels import GRUCell, GRUStack, Head, Rows, check_weights

MODES = ("exact", "incremental")
# physical bounds of a measured pose (metres from the start pose, metres a decision step): a
# pose beyond them is an odometry fault or a unit error, refused before the memory changes
POSE_RANGE_M, POSE_STEP_M = 1e5, 5.0
LONG_EXACT = 2000  # exact reads past this many steps are logged once, with their cost
logger = logging.getLogger(__name__)


def _pose_array(pose, what: str) -> np.ndarray:
    """``pose`` as a float64 array (x, y, theta); anything else (two numbers, a string,
    NaN) is refused with one line naming ``what``."""
    try:
        p = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        p = None
    if p is None or p.shape != (3,) or not np.isfinite(p).all():
        shown = " ".join(repr(pose).split())[:80]  # an array's repr spans lines
        raise InputError(f"{what} must be three finite numbers (x, y, theta), got {shown}")
    return p


class TrajectoryMemory:
    def __init__(self, encoder: TrajectoryEncoder, mode: str | None = None,
                 move_eps: float = 0.02, turn_eps_deg: float = 1.0, window: int | None = None,
                 backend: str | None = None, weights: str = "float32"):
        """
        Args:
            encoder: a trained encoder (put in eval mode; its weights are not changed).
                The recurrences copy its weights here, so build a new memory after
                changing them.
            mode: ``exact`` or ``incremental``; default incremental for causal encoders
                (gru, lstm) and exact otherwise. A read in exact mode costs O(t) for a
                Bi-GRU or Transformer (the whole prefix is re-encoded); incremental is O(1).
            window: exact mode only: re-encode only the last ``window`` steps, so a read
                costs O(window). The memory then equals the batch encoding of the last
                ``window`` feature rows of the path (``encoder(x[:, t - window:t])`` with
                ``x`` the motion features of steps 1..t: positions and headings are still
                measured from the start, so this is not the encoding of the last
                ``window`` actions replayed from the origin). Below ``window`` steps it is
                the exact memory.
            backend: ``numba`` or ``numpy`` for the GRU recurrences (default numba when
                installed; see :mod:`bitnav.memory.kernels`).
            weights: ``float32`` (default: the encoder's numbers to float32 rounding) or
                ``float16``: the recurrences' and the head's weights rounded to IEEE halves,
                which halves the bytes a step reads (the whole incremental GRU then fits
                a 2 MB L2 cache). Arithmetic stays float32; z then differs from the float32
                memory by about 1e-4 (`bitnav bench`'s ``fp16_max_abs_z_diff``: 5.4e-5
                incremental, 9.9e-5 exact for the shipped encoders).
        """
        arch = encoder.config.arch
        mode = mode or ("incremental" if arch in ("gru", "lstm") else "exact")
        if mode not in MODES:
            raise InputError(f"unknown memory mode {mode!r} (choose exact or incremental)")
        if mode == "incremental" and arch not in ("gru", "lstm"):
            raise InputError(f"incremental mode needs a causal encoder (gru or lstm), not {arch!r}")
        if window is not None and (mode != "exact" or isinstance(window, bool) or not isinstance(window, int)
                                   or window < 1):
            raise InputError(f"window must be a whole number >= 1, for the exact mode only (got {window!r} "
                             f"in {mode} mode)")
        self.encoder = encoder.eval()
        try:
            check_weights(weights)
        except ValueError as e:
            raise InputError(str(e)) from None
        self.mode = mode
        self.window = window
        self.backend, self.weights = backend, weights
        self.feature_set = encoder.config.feature_set
        self.columns = FEATURE_SETS[self.feature_set]
        self.kin = encoder.kinematics
        self.move_eps, self.turn_eps = move_eps, math.radians(turn_eps_deg)
        self._cells = self._build_cells()
        # only the torch read-out (exact mode without NumPy cells) re-reads the feature
        # rows; the incremental mode keeps O(1) state, the exact Bi-GRU its own caches
        self._keep_rows = mode == "exact" and self._cells is None
        self._head = Head(encoder.head, backend, weights, encoder.config.z_scales)
        self.reset()

    def _head_outputs(self, pooled: np.ndarray) -> dict[str, np.ndarray]:
        """Eq. (11)-(12) on h-bar (pooled_dim,); the numbers of ``TrajectoryEncoder.head_outputs``."""
        z, u, hidden = self._head(pooled, self._slot_from())
        return {"z": z, "u": u, "hidden": hidden, "pooled": pooled}

    def _slot_from(self) -> np.ndarray | None:
        """What a ``slot_input: heading`` slot reads: the newest feature row's heading columns."""
        cols = self.encoder.config.slot_columns
        return None if cols is None else self._last_row[list(cols)]

    def _build_cells(self):
        """NumPy copies of the recurrences this mode steps (None: stay with torch)."""
        bb, arch = self.encoder.backbone, self.encoder.config.arch
        be = self.backend
        w = self.weights
        if self.mode == "incremental" and arch == "gru":
            return GRUStack(bb.rnn, be, w)
        if self.mode == "exact" and arch == "bigru":
            return [{"fwd": GRUCell(layer["fwd"], 0, be, w), "bwd": GRUCell(layer["bwd"], 0, be, w)} for layer in bb.layers]
        if w != "float32":
            raise InputError(f"weights={w!r} needs the GRU kernels: an incremental gru or an exact bigru memory, "
                             f"not {self.mode} {arch}")
        return None

    # ---------------------------------------------------------------- state
    def reset(self, start_pose=None) -> None:
        """Forget the trajectory. ``start_pose`` (x, y, theta) anchors pose steps."""
        self.t = 0
        self._k = 0  # heading in turn units (action steps)
        self._c = np.zeros(2)
        self._cmd = (np.zeros(2), 0, 0)  # the commands' dead reckoning (c, heading units, last turn), for cmd: columns
        self._theta = 0.0
        self._pose0 = None if start_pose is None else _pose_array(start_pose, "start_pose")
        self._last_raw_theta = None if start_pose is None else float(self._pose0[2])
        self._rows = Rows(len(self.columns))
        self._last_row = None  # the newest feature row
        self._per_step = [self._rows]  # every per-step buffer, for the window to trim
        self._h = None  # incremental lstm: recurrent state; exact bigru: layer-1 forward state
        self._sum = None  # incremental lstm: running sum of top-layer outputs (float64); a GRU's lives in its GRUStack
        if self._cells is not None and self.mode == "incremental":
            self._cells.reset()
        self._cache: dict[str, np.ndarray] | None = None
        if self._cells is not None and self.mode == "exact":  # exact bigru caches, one row per step
            H = self._cells[0]["fwd"].H
            self._h1f = Rows(H)  # layer-1 forward outputs
            self._gi1f = Rows(3 * H)  # layer-1 forward input gates (a window restarts that direction)
            self._gi1b = Rows(3 * H)  # layer-1 backward input gates
            self._a2 = {d: Rows(3 * H) for d in ("fwd", "bwd")} if len(self._cells) > 1 else None
            self._per_step += [self._h1f, self._gi1f, self._gi1b, *(self._a2 or {}).values()]

    def _row(self, c, theta, d_theta, f_fwd, f_turn, delta_x, cmd=None) -> np.ndarray:
        return feature_row(self.feature_set, c, theta, d_theta, f_fwd, f_turn, delta_x, cmd=cmd)

    def _advance_commands(self, a) -> tuple:
        """The commands' dead reckoning after action ``a`` (not stored until the step is taken)."""
        c, k, _ = self._cmd
        d_k = 1 if a == TURN_LEFT else (-1 if a == TURN_RIGHT else 0)
        k += d_k
        if a == FORWARD:
            theta = k * self.kin.turn_angle
            c = c + self.kin.step_length * np.array([math.cos(theta), math.sin(theta)])
        return c, k, d_k

    def _cmd_state(self, cmd) -> tuple:
        c, k, d_k = cmd
        return c, k * self.kin.turn_angle, d_k * self.kin.turn_angle

    def step(self, action=None, pose=None) -> None:
        """Advance by one decision step: an action, or a measured pose (x, y, theta), or
        both (a ``7d_cmd`` memory needs both for a pose step: what was sent and what moved)."""
        if pose is None and action is None:
            raise InputError("step() needs an action or a pose")
        a = None if action is None else parse_action(action)
        if pose is not None and a is None and needs_commands(self.feature_set):
            raise InputError(f"a {self.feature_set} memory reads the command as well as the pose: "
                             "step(action, pose=...); the memory was not changed")
        if pose is None:
            self._cmd = self._advance_commands(a)
            d_k = self._cmd[2]
            self._k += d_k
            theta = self._k * self.kin.turn_angle
            delta = self.kin.step_length if a == FORWARD else 0.0
            self._c = self._c + delta * np.array([math.cos(theta), math.sin(theta)])
            row = self._row(self._c, theta, d_k * self.kin.turn_angle, float(a == FORWARD),
                            float(a in (TURN_LEFT, TURN_RIGHT)), delta, cmd=self._cmd_state(self._cmd))
        else:
            cmd = self._advance_commands(a) if a is not None else self._cmd
            row = self._pose_row(pose, a, cmd)
            self._cmd = cmd
        self._last_row = row
        if self._keep_rows:
            self._rows.append(row)
        if self.window is not None:  # a window reads only the last rows: memory stays O(window)
            for rows in self._per_step:
                rows.keep_last(self.window)
        self.t += 1
        self._cache = None
        if self.mode == "exact" and self.window is None and self.t == LONG_EXACT + 1:
            per_step = self.bytes_per_step()
            logger.warning("exact %s memory at t = %d: it keeps %.1f KiB a step (%.0f MiB at 10^5 steps) and "
                           "every read re-encodes all t steps; pass window=N to bound both",
                           self.encoder.config.arch, self.t, per_step / 1024, per_step * 1e5 / 2**20)
        if self.mode == "incremental":
            self._step_incremental(row)
        elif self._cells is not None:
            self._step_exact_bigru(row)

    def bytes_per_step(self) -> int:
        """What one more step adds to the memory's buffers, in bytes: 0 for the incremental
        memory and for a window (bounded), the feature row and the recurrences' kept gate
        rows otherwise (the exact memory grows linearly with t)."""
        if self.mode == "incremental" or self.window is not None:
            return 0
        return int(sum(rows.view.shape[1] * 4 for rows in self._per_step))

    def extend(self, actions, progress: bool = False) -> None:
        """:meth:`step` through many actions, with a progress bar if ``progress``."""
        for a in tqdm(actions, desc="memory", unit="step", disable=not progress):
            self.step(a)

    def _step_incremental(self, row: np.ndarray) -> None:
        if self._cells is not None:  # GRU kernels: one step of every layer, the sum and the last output
            self._cells.step(row)
            return
        with torch.no_grad():  # LSTM through torch
            y, self._h = self.encoder.backbone.rnn(torch.from_numpy(row)[None, None], self._h)
        out = y[0, 0].double().numpy()
        self._sum = out if self._sum is None else self._sum + out
        self._last = out

    def _step_exact_bigru(self, row: np.ndarray) -> None:
        """Everything of the prefix that one more step cannot change, updated in O(1)."""
        first = self._cells[0]
        gi = first["fwd"].input_gates(row[None])[0]
        self._h = first["fwd"].step(gi, np.zeros(first["fwd"].H, np.float32) if self._h is None else self._h)
        self._h1f.append(self._h)
        if self.window is not None:
            self._gi1f.append(gi)
        self._gi1b.append(first["bwd"].input_gates(row[None])[0])
        if self._a2 is not None:  # layer 2 reads [h1f; h1b]: the h1f half of its input gates is fixed
            H = first["fwd"].H
            for d, cell in self._cells[1].items():
                self._a2[d].append(cell.input_gates(self._h[None], slice(0, H))[0])

    def _pose_row(self, pose, a, cmd) -> np.ndarray:
        p = _pose_array(pose, "pose")
        if self._pose0 is None:
            raise InputError("pose steps need reset(start_pose=(x, y, theta)) first")
        th0 = self._pose0[2]
        rel = p[:2] - self._pose0[:2]
        c = np.array([math.cos(th0) * rel[0] + math.sin(th0) * rel[1], -math.sin(th0) * rel[0] + math.cos(th0) * rel[1]])
        step = c - self._c
        if np.abs(rel).max() > POSE_RANGE_M or abs(p[2]) > 1e6:  # checked before anything changes
            raise InputError(f"pose {tuple(float(v) for v in p)} is more than {POSE_RANGE_M:g} m from the start "
                             "pose (or its heading is not in radians): not a plausible odometry reading")
        if np.linalg.norm(step) > POSE_STEP_M:
            raise InputError(f"pose jumps {np.linalg.norm(step):.2f} m in one step (at most {POSE_STEP_M:g} m): "
                             "an odometry fault; the memory was not changed")
        d_raw = p[2] - self._last_raw_theta
        d_theta = (d_raw + math.pi) % (2 * math.pi) - math.pi  # the same step as np.unwrap
        self._last_raw_theta = float(p[2])
        self._theta += d_theta
        self._c = c
        delta_x = step[0] * math.cos(self._theta) + step[1] * math.sin(self._theta)
        if a is not None:
            f_fwd, f_turn = float(a == FORWARD), float(a in (TURN_LEFT, TURN_RIGHT))
        else:
            f_fwd, f_turn = float(np.linalg.norm(step) > self.move_eps), float(abs(d_theta) > self.turn_eps)
        return self._row(c, self._theta, d_theta, f_fwd, f_turn, delta_x, cmd=self._cmd_state(cmd))

    # ---------------------------------------------------------------- read-out
    def _read(self) -> dict[str, np.ndarray]:
        """The outputs for the trajectory so far as float32 arrays without a batch dimension
        (z, u, hidden, pooled), computed once per step and kept until the next."""
        if self._cache is not None:
            return self._cache
        if self.t == 0:
            raise InputError("the memory is empty: step() at least once first")
        enc = self.encoder
        n = self.t if self.window is None else min(self.t, self.window)  # steps re-encoded
        mean_last = enc.config.pooling == "mean_last"
        if self.mode == "incremental" and self._cells is not None:  # GRU kernels
            out = self._head.of_stack(self._cells, self.t, mean_last, self._slot_from())
        elif self.mode == "incremental":  # LSTM
            pooled = self._sum / self.t
            out = self._head_outputs((np.concatenate([pooled, self._last]) if mean_last else pooled).astype(np.float32))
        elif self._cells is not None:
            out = self._bigru_exact(n)
        else:
            x = torch.from_numpy(self._rows.view[-n:].copy())[None]  # (1, n, F)
            with torch.no_grad():
                o = enc(x, torch.tensor([n]))
            out = {k: getattr(o, k)[0].numpy() for k in ("z", "u", "hidden", "pooled")}
        if enc.config.heading_dims:  # h-bar beside the slot's unit vector
            slot = enc.heading_slot(torch.from_numpy(out["z"])).numpy()
            out["pooled_slot"] = np.concatenate([out["pooled"], slot]).astype(np.float32)
        self._cache = out
        return out

    def outputs(self) -> EncoderOutput:
        """Encoder outputs for the trajectory so far, each with a batch dimension of 1."""
        return EncoderOutput(**{k: torch.from_numpy(v)[None] for k, v in self._read().items()})

    def _bigru_exact(self, n: int) -> dict[str, np.ndarray]:
        """The Bi-GRU over the last ``n`` steps (all t of them unless a window cuts it)."""
        cells = self._cells
        H = cells[0]["fwd"].H
        h_bwd = cells[0]["bwd"].run(self._gi1b.view[-n:], reverse=True)  # (n, H): starts at the newest step
        cut = n < self.t  # a window: layer 1 forward restarts at its first step
        h_fwd = cells[0]["fwd"].run(self._gi1f.view[-n:]) if cut else self._h1f.view  # (n, H)
        for i, layer in enumerate(cells[1:], start=1):
            if i == 1 and not cut:  # cached h1f half + the h1b half of the input gates
                g = {d: self._a2[d].view + c.input_gates(h_bwd, slice(H, None), with_bias=False)
                     for d, c in layer.items()}
            else:
                x = np.concatenate([h_fwd, h_bwd], axis=1)
                g = {d: c.input_gates(x) for d, c in layer.items()}
            h_fwd, h_bwd = layer["fwd"].run(g["fwd"]), layer["bwd"].run(g["bwd"], reverse=True)
        pooled = np.concatenate([h_fwd.mean(0, dtype=np.float64), h_bwd.mean(0, dtype=np.float64)])
        if self.encoder.config.pooling == "mean_ends":  # the two outputs that have seen all n steps
            pooled = np.concatenate([pooled, h_fwd[-1], h_bwd[0]])
        return self._head_outputs(pooled.astype(np.float32))

    def embedding(self, output: str = "z") -> torch.Tensor:
        """The memory vector: ``z`` (default), ``hidden``, ``pooled`` or ``pooled_slot``; shape (D,)."""
        self.encoder.config.output_dim(output)  # an unknown name is refused here
        return torch.from_numpy(self._read()[output])
