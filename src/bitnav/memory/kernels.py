"""Batch-1 GRU recurrences in NumPy for the streaming memory.

At batch size 1 a GRU step is one matrix-vector product (3H x H) and a handful of
element-wise operations on vectors of length H. ``nn.GRU`` spends most of such a step in
dispatch and allocation; NumPy's per-call cost is a fraction of it, so the recurrences
of the streaming memory run here, on weights copied once from the trained ``nn.GRU``.
The results agree with ``nn.GRU`` to float32 rounding (tests/test_memory.py).

The gate equations are PyTorch's (r, z, n in that order along the 3H axis):
r = sigma(W_ir x + b_ir + W_hr h + b_hr), z = sigma(W_iz x + b_iz + W_hz h + b_hz),
n = tanh(W_in x + b_in + r * (W_hn h + b_hn)), h' = (1 - z) * n + z * h.
"""

from __future__ import annotations

import numpy as np
from torch import nn


def _sigmoid_(x: np.ndarray) -> np.ndarray:
    """In-place logistic function, as 0.5 + 0.5 tanh(x / 2) (no overflow, one transcendental)."""
    x *= 0.5
    np.tanh(x, out=x)
    x *= 0.5
    x += 0.5
    return x


class GRUCell:
    """One direction of one GRU layer, with the weights of ``nn.GRU`` layer ``layer``."""

    def __init__(self, gru: nn.GRU, layer: int = 0):
        get = lambda name: getattr(gru, f"{name}_l{layer}").detach().cpu().numpy().astype(np.float32)  # noqa: E731
        W_ih, W_hh, b_ih, b_hh = get("weight_ih"), get("weight_hh"), get("bias_ih"), get("bias_hh")
        self.H = H = W_hh.shape[1]
        self.W_ih_T = np.ascontiguousarray(W_ih.T)  # (in, 3H): row-major GEMM operand
        self._W_hh = np.ascontiguousarray(W_hh)  # (3H, H)
        # b_hr and b_hz add to the input gates, so they ride along with b_ih; b_hn sits inside r * (.)
        self._b_gi = b_ih.copy()
        self._b_gi[: 2 * H] += b_hh[: 2 * H]
        self._b_hn = b_hh[2 * H:].copy()
        self._gh = np.empty(3 * H, np.float32)
        self._rz = np.empty(2 * H, np.float32)

    def input_gates(self, x: np.ndarray, cols: slice | None = None, with_bias: bool = True) -> np.ndarray:
        """W_ih x (+ biases) for every row of x (T, in) -> (T, 3H), one GEMM.

        ``cols`` restricts W_ih to some of its input columns (x then holds just those), for
        inputs whose other part was projected earlier. The gate biases folded in here are
        b_ih and the r, z parts of b_hh; :meth:`step` expects exactly that.
        """
        W = self.W_ih_T if cols is None else self.W_ih_T[cols]
        g = x @ W
        if with_bias:
            g += self._b_gi
        return g

    def step(self, gi: np.ndarray, h: np.ndarray) -> np.ndarray:
        """The next state from the input gates ``gi`` (3H,) and the state ``h`` (H,)."""
        H, gh, rz = self.H, self._gh, self._rz
        np.matmul(self._W_hh, h, out=gh)
        gh[2 * H:] += self._b_hn
        np.add(gi[: 2 * H], gh[: 2 * H], out=rz)
        _sigmoid_(rz)
        n = gh[2 * H:] * rz[:H]
        n += gi[2 * H:]
        np.tanh(n, out=n)
        h_new = h - n  # h' = n + z * (h - n)
        h_new *= rz[H:]
        h_new += n
        return h_new

    def run(self, gi: np.ndarray, h0: np.ndarray | None = None, reverse: bool = False) -> np.ndarray:
        """Outputs (T, H) over the input gates ``gi`` (T, 3H); ``reverse`` reads time backwards.

        Output row s is the state after reading step s, in the original time order.
        """
        T = gi.shape[0]
        out = np.empty((T, self.H), np.float32)
        h = np.zeros(self.H, np.float32) if h0 is None else h0
        order = range(T - 1, -1, -1) if reverse else range(T)
        for s in order:
            h = self.step(gi[s], h)
            out[s] = h
        return out


class Rows:
    """A growing (t, D) float32 array with amortised O(1) appends."""

    def __init__(self, dim: int, capacity: int = 256):
        self._a = np.empty((capacity, dim), np.float32)
        self.n = 0

    def append(self, row: np.ndarray) -> None:
        if self.n == len(self._a):
            grown = np.empty((2 * len(self._a), self._a.shape[1]), np.float32)
            grown[: self.n] = self._a
            self._a = grown
        self._a[self.n] = row
        self.n += 1

    @property
    def view(self) -> np.ndarray:
        return self._a[: self.n]
