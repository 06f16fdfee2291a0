"""Batch-1 GRU recurrences for the streaming memory: NumPy (the reference) and numba kernels.

At batch size 1 a GRU step is one matrix-vector product (3H x H) and a handful of
element-wise operations on vectors of length H. ``nn.GRU`` spends most of such a step in
dispatch and allocation; NumPy's per-call cost is a fraction of it, but still most of a
step at H = 256 (a dozen calls on 256-vectors). The numba kernels (``backend="numba"``,
the default when numba is installed) fuse a step into one compiled loop and run a whole
recurrence in one call from Python, on the same weights, resident in the cell. Both agree
with ``nn.GRU`` to float32 rounding (tests/test_memory.py, tests/test_speed_kernels.py).
At H = 256 a step then costs about one read of W_hh (768 KB) from cache: the product is
bound by cache bandwidth, not by arithmetic.

The gate equations are PyTorch's (r, z, n in that order along the 3H axis):
r = sigma(W_ir x + b_ir + W_hr h + b_hr), z = sigma(W_iz x + b_iz + W_hz h + b_hz),
n = tanh(W_in x + b_in + r * (W_hn h + b_hn)), h' = (1 - z) * n + z * h.
"""

from __future__ import annotations

import numpy as np
from torch import nn

from ..models.backbones import numba

BACKENDS = ("numba", "numpy")
DEFAULT_BACKEND = "numba" if numba is not None else "numpy"


def _sigmoid_(x: np.ndarray) -> np.ndarray:
    """In-place logistic function, as 0.5 + 0.5 tanh(x / 2) (no overflow, one transcendental)."""
    x *= 0.5
    np.tanh(x, out=x)
    x *= 0.5
    x += 0.5
    return x


# ------------------------------------------------------------------ numba kernels
# Written as scalar loops over 1-D rows so that LLVM vectorises them. tanh is a rational
# approximation (Eigen's, max abs error 3e-7 against float64 tanh), since numba's np.tanh is
# a scalar libm call per element, ten times slower than the whole matrix-vector product.


def _tanh(x):
    x = min(max(x, np.float32(-7.90531110763549805)), np.float32(7.90531110763549805))
    x2 = x * x
    p = x2 * np.float32(-2.76076847742355e-16) + np.float32(2.00018790482477e-13)
    p = p * x2 + np.float32(-8.60467152213735e-11)
    p = p * x2 + np.float32(5.12229709037114e-08)
    p = p * x2 + np.float32(1.48572235717979e-05)
    p = p * x2 + np.float32(6.37261928875436e-04)
    p = p * x2 + np.float32(4.89352455891786e-03)
    q = x2 * np.float32(1.19825839466702e-06) + np.float32(1.18534705686654e-04)
    q = q * x2 + np.float32(2.26843463243900e-03)
    q = q * x2 + np.float32(4.89352518554385e-03)
    return p * x / q


def _matvec(W, v, out):
    """out = W v for W (R, C), four rows at a time (four dot products share each load of v)."""
    R, C = W.shape
    for j in range(R - R % 4, R):
        s = np.float32(0.0)
        for k in range(C):
            s += W[j, k] * v[k]
        out[j] = s
    for j in range(0, R - R % 4, 4):
        s0 = s1 = s2 = s3 = np.float32(0.0)
        w0, w1, w2, w3 = W[j], W[j + 1], W[j + 2], W[j + 3]
        for k in range(C):
            vk = v[k]
            s0 += w0[k] * vk
            s1 += w1[k] * vk
            s2 += w2[k] * vk
            s3 += w3[k] * vk
        out[j], out[j + 1], out[j + 2], out[j + 3] = s0, s1, s2, s3


def _gru_step(gi, h, W_hh, b_hn, gh, h_out):
    """The GRU step of :meth:`GRUCell.step`: input gates gi (3H,), state h (H,) -> h_out (H,)."""
    H = h.shape[0]
    _matvec(W_hh, h, gh)
    for j in range(H):
        r = np.float32(0.5) + np.float32(0.5) * _tanh(np.float32(0.5) * (gi[j] + gh[j]))
        z = np.float32(0.5) + np.float32(0.5) * _tanh(np.float32(0.5) * (gi[H + j] + gh[H + j]))
        n = _tanh(gi[2 * H + j] + r * (gh[2 * H + j] + b_hn[j]))
        h_out[j] = n + z * (h[j] - n)


def _gru_run(gi, h0, W_hh, b_hn, reverse, out):
    """The whole recurrence over gi (T, 3H) into out (T, H), in one call."""
    T = gi.shape[0]
    gh = np.empty(gi.shape[1], np.float32)
    h = h0.copy()
    for i in range(T):
        s = T - 1 - i if reverse else i
        _gru_step(gi[s], h, W_hh, b_hn, gh, out[s])
        h = out[s]


def _gru_layer_step(x, W_ih, b_gi, h, W_hh, b_hn, gi, gh, h_out):
    """One step of one layer from its input x: gi = W_ih x + b, then :func:`_gru_step`."""
    _matvec(W_ih, x, gi)
    for j in range(gi.shape[0]):
        gi[j] += b_gi[j]
    _gru_step(gi, h, W_hh, b_hn, gh, h_out)


if numba is not None:
    _jit = numba.njit(cache=True, fastmath=True)
    _tanh = numba.njit(cache=True, fastmath=True, inline="always")(_tanh)
    _matvec = _jit(_matvec)
    _gru_step = _jit(_gru_step)
    _gru_run = _jit(_gru_run)
    _gru_layer_step = _jit(_gru_layer_step)


class GRUCell:
    """One direction of one GRU layer, with the weights of ``nn.GRU`` layer ``layer``.

    ``backend``: ``numba`` (fused compiled kernels) or ``numpy`` (the reference); the
    default is numba when it is installed.
    """

    def __init__(self, gru: nn.GRU, layer: int = 0, backend: str | None = None):
        backend = backend or DEFAULT_BACKEND
        if backend not in BACKENDS or (backend == "numba" and numba is None):
            raise ValueError(f"unknown or unavailable GRU backend {backend!r} (numba installed: {numba is not None})")
        self.backend = backend
        get = lambda name: getattr(gru, f"{name}_l{layer}").detach().cpu().numpy().astype(np.float32)  # noqa: E731
        W_ih, W_hh, b_ih, b_hh = get("weight_ih"), get("weight_hh"), get("bias_ih"), get("bias_hh")
        self.H = H = W_hh.shape[1]
        self.W_ih_T = np.ascontiguousarray(W_ih.T)  # (in, 3H): row-major GEMM operand
        self._W_hh = np.ascontiguousarray(W_hh)  # (3H, H)
        # b_hr and b_hz add to the input gates, so they ride along with b_ih; b_hn sits inside r * (.)
        self._b_gi = b_ih.copy()
        self._b_gi[: 2 * H] += b_hh[: 2 * H]
        self._b_hn = b_hh[2 * H:].copy()
        self._W_ih = np.ascontiguousarray(W_ih)  # (3H, in): the numba kernels' row-major operand
        self._gh = np.empty(3 * H, np.float32)
        self._gi = np.empty(3 * H, np.float32)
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
        """The next state (H,) from the input gates ``gi`` (3H,) and the state ``h`` (H,)."""
        if self.backend == "numba":
            h_new = np.empty(self.H, np.float32)
            _gru_step(gi, h, self._W_hh, self._b_hn, self._gh, h_new)
            return h_new
        return self._step_numpy(gi, h)

    def layer_step(self, x: np.ndarray, h: np.ndarray) -> np.ndarray:
        """The next state (H,) from this layer's input ``x`` (in,) and the state ``h`` (H,):
        the input projection and the step together (one kernel call with numba)."""
        if self.backend == "numba":
            h_new = np.empty(self.H, np.float32)
            _gru_layer_step(np.ascontiguousarray(x, np.float32), self._W_ih, self._b_gi, h, self._W_hh,
                            self._b_hn, self._gi, self._gh, h_new)
            return h_new
        return self.step(self.input_gates(x[None])[0], h)

    def _step_numpy(self, gi: np.ndarray, h: np.ndarray) -> np.ndarray:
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
        if self.backend == "numba":
            _gru_run(np.ascontiguousarray(gi, np.float32), h, self._W_hh, self._b_hn, reverse, out)
            return out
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

    def keep_last(self, n: int) -> None:
        """Drop all but the last ``n`` rows once there are 2n of them (amortised O(1) a row)."""
        if self.n >= 2 * n:
            self._a[:n] = self._a[self.n - n: self.n]
            self.n = n

    @property
    def view(self) -> np.ndarray:
        return self._a[: self.n]
