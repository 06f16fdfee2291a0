"""Batch-1 GRU recurrences for the streaming memory: NumPy (the reference) and numba kernels.

At batch size 1 a GRU step is one matrix-vector product (3H x H) and a handful of
element-wise operations on vectors of length H. ``nn.GRU`` spends most of such a step in
dispatch and allocation; NumPy's per-call cost is a fraction of it, but still most of a
step at H = 256 (a dozen calls on 256-vectors). The numba kernels (``backend="numba"``,
the default when numba is installed) fuse a step into one compiled loop, run a whole
recurrence (:class:`GRUCell`), or one step of every layer (:class:`GRUStack`), in one call
from Python, on weights resident in the object, and compute the head (:class:`Head`) the
same way. Both agree with ``nn.GRU`` to float32 rounding (tests/test_memory.py,
tests/test_speed_kernels.py).

What bounds a step is reading the weights: a 768 x 256 float32 matrix (768 KB) from the
2 MB L2 takes about 8-10 us. The incremental GRU reads three of them and the head a step
(3 MB, more than L2 holds), so ``weights="float16"`` keeps IEEE halves (1.5 MB, converted
to float32 in registers; the arithmetic stays float32) for a memory that must be fast
rather than exact to 1e-5 (docs/speed.md has both, and the z difference).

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


def _f32(w):
    """A weight as float32 (the pure-Python stand-in; under numba, :func:`_f32` also reads
    uint16 weights as the bits of IEEE halves)."""
    return w


def _matvec(W, v, out):
    """out = W v for W (R, C), eight rows at a time (eight dot products share each load of v).

    W is float32, or uint16 holding IEEE half-precision bits (``weights="float16"``): the
    products and sums are float32 either way; halves only halve the bytes read."""
    R, C = W.shape
    R8 = R - R % 8
    for j in range(R8, R):
        s = np.float32(0.0)
        for k in range(C):
            s += _f32(W[j, k]) * v[k]
        out[j] = s
    for j in range(0, R8, 8):
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = np.float32(0.0)
        for k in range(C):
            vk = v[k]
            s0 += _f32(W[j, k]) * vk
            s1 += _f32(W[j + 1, k]) * vk
            s2 += _f32(W[j + 2, k]) * vk
            s3 += _f32(W[j + 3, k]) * vk
            s4 += _f32(W[j + 4, k]) * vk
            s5 += _f32(W[j + 5, k]) * vk
            s6 += _f32(W[j + 6, k]) * vk
            s7 += _f32(W[j + 7, k]) * vk
        out[j], out[j + 1], out[j + 2], out[j + 3] = s0, s1, s2, s3
        out[j + 4], out[j + 5], out[j + 6], out[j + 7] = s4, s5, s6, s7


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


def _gru_layer_step(x, W_ih, transposed, b_gi, h, W_hh, b_hn, gi, gh, h_out):
    """One step of one layer from its input x: gi = W_ih x + b, then :func:`_gru_step`.

    W_ih is (3H, in), or (in, 3H) when ``transposed`` (inputs narrower than
    :data:`NARROW_INPUT`, the motion features): a product over 7 columns does not
    vectorise, 7 scaled rows of 3H do."""
    G = gi.shape[0]
    if transposed:  # gi = b + sum_k x_k W_ih[k]
        for j in range(G):
            gi[j] = b_gi[j]
        for k in range(W_ih.shape[0]):
            xk = x[k]
            for j in range(G):
                gi[j] += _f32(W_ih[k, j]) * xk
    else:
        _matvec(W_ih, x, gi)
        for j in range(G):
            gi[j] += b_gi[j]
    _gru_step(gi, h, W_hh, b_hn, gh, h_out)


def _gru_stack_step(x, W_ih, transposed, b_gi, W_hh, b_hn, h, gi, gh, total, last):
    """One step of every layer of a stacked GRU, in place: x (in,) -> h (L, H), the top
    layer's output added to ``total`` (float64) and copied to ``last``. W_ih is a tuple of
    the L input weights (the first reads x, the others H-vectors); W_hh is (L, 3H, H)."""
    inp = x
    for layer in range(h.shape[0]):
        # _gru_step reads h[layer] whole (the product) before it writes it: in place is safe
        _gru_layer_step(inp, W_ih[layer], transposed[layer], b_gi[layer], h[layer], W_hh[layer], b_hn[layer],
                        gi, gh, h[layer])
        inp = h[layer]
    for j in range(last.shape[0]):
        last[j] = inp[j]
        total[j] += inp[j]


def _pooled(total, t, last, mean_last, out):
    """h-bar of the incremental memory: total / t, then the newest output if ``mean_last``."""
    H = total.shape[0]
    inv = 1.0 / t
    for j in range(H):
        out[j] = total[j] * inv
    if mean_last:
        for j in range(H):
            out[H + j] = last[j]


def _head(pooled, W1, b1, W2, b2, scale, hidden, u, z):
    """Eq. (11)-(12) on h-bar: hidden = relu(W1 h-bar + b1), u = W2 hidden + b2, z = scale u / |u|
    (F.normalize's eps; ``scale`` is 1 without a heading slot). W1, W2 are the ``nn.Linear``
    weights, (out, in)."""
    _matvec(W1, pooled, hidden)
    for j in range(hidden.shape[0]):
        hidden[j] = max(hidden[j] + b1[j], np.float32(0.0))
    _matvec(W2, hidden, u)
    n2 = 0.0
    for j in range(u.shape[0]):
        u[j] += b2[j]
        n2 += u[j] * u[j]
    inv = scale / max(np.sqrt(n2), 1e-12)
    for j in range(u.shape[0]):
        z[j] = u[j] * inv


def _pooled_head(total, t, last, mean_last, W1, b1, W2, b2, scale, pooled, hidden, u, z):
    """:func:`_pooled` then :func:`_head`, in one call."""
    _pooled(total, t, last, mean_last, pooled)
    _head(pooled, W1, b1, W2, b2, scale, hidden, u, z)


if numba is not None:
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def _f32(typingctx, w):  # noqa: F811 -- the compiled form of the stand-in above
        if w == types.float32:
            return types.float32(w), lambda context, builder, sig, args: args[0]
        if w == types.uint16:  # the bits of a half: one vcvtph2ps per 16 weights with AVX-512/F16C
            return types.float32(w), lambda context, builder, sig, args: builder.fpext(
                builder.bitcast(args[0], ir.HalfType()), ir.FloatType())
        return None

    # error_model="numpy": no ZeroDivisionError branch on each division, which would keep LLVM
    # from vectorising the gate loops (their tanh is a rational function)
    _jit = numba.njit(cache=True, fastmath=True, error_model="numpy")
    _tanh = numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")(_tanh)
    _matvec = _jit(_matvec)
    _gru_step = _jit(_gru_step)
    _gru_run = _jit(_gru_run)
    _gru_layer_step = _jit(_gru_layer_step)
    _gru_stack_step = _jit(_gru_stack_step)
    _pooled = _jit(_pooled)
    _head = _jit(_head)
    _pooled_head = _jit(_pooled_head)

WEIGHTS = ("float32", "float16")
NARROW_INPUT = 32  # inputs narrower than this are kept as W_ih^T (in, 3H) for the kernels


def _stored(W: np.ndarray, weights: str) -> np.ndarray:
    """W as float32, or rounded to IEEE halves (``float16``) and kept as float32 values:
    every path (NumPy, BLAS GEMMs, numba) then computes with the same rounded weights."""
    return W.astype(np.float16).astype(np.float32) if weights == "float16" else W


def _kernel_operand(W: np.ndarray, weights: str) -> np.ndarray:
    """The numba kernels' row-major operand: float32, or the bits of halves (uint16)."""
    W = np.ascontiguousarray(W)
    return W.astype(np.float16).view(np.uint16) if weights == "float16" else W


def check_weights(weights: str) -> None:
    if weights not in WEIGHTS:
        raise ValueError(f"unknown weight precision {weights!r} (choose float32 or float16)")


class GRUCell:
    """One direction of one GRU layer, with the weights of ``nn.GRU`` layer ``layer``.

    ``backend``: ``numba`` (fused compiled kernels) or ``numpy`` (the reference); the
    default is numba when it is installed.
    """

    def __init__(self, gru: nn.GRU, layer: int = 0, backend: str | None = None, weights: str = "float32"):
        backend = backend or DEFAULT_BACKEND
        if backend not in BACKENDS or (backend == "numba" and numba is None):
            raise ValueError(f"unknown or unavailable GRU backend {backend!r} (numba installed: {numba is not None})")
        check_weights(weights)
        self.backend, self.weights = backend, weights
        get = lambda name: getattr(gru, f"{name}_l{layer}").detach().cpu().numpy().astype(np.float32)  # noqa: E731
        W_ih, W_hh = _stored(get("weight_ih"), weights), _stored(get("weight_hh"), weights)
        b_ih, b_hh = get("bias_ih"), get("bias_hh")
        self.H = H = W_hh.shape[1]
        self.W_ih_T = np.ascontiguousarray(W_ih.T)  # (in, 3H): row-major GEMM operand
        self._W_hh = np.ascontiguousarray(W_hh)  # (3H, H), float32 (the NumPy path's operand)
        # b_hr and b_hz add to the input gates, so they ride along with b_ih; b_hn sits inside r * (.)
        self._b_gi = b_ih.copy()
        self._b_gi[: 2 * H] += b_hh[: 2 * H]
        self._b_hn = b_hh[2 * H:].copy()
        # the numba kernels' row-major operands: (3H, in) and (3H, H), float32 or half bits
        self._ih_transposed = W_ih.shape[1] < NARROW_INPUT  # the kernels read a narrow W_ih transposed
        self._k_W_ih = _kernel_operand(W_ih.T if self._ih_transposed else W_ih, weights)
        self._k_W_hh = _kernel_operand(W_hh, weights)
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
            _gru_step(gi, h, self._k_W_hh, self._b_hn, self._gh, h_new)
            return h_new
        return self._step_numpy(gi, h)

    def layer_step(self, x: np.ndarray, h: np.ndarray) -> np.ndarray:
        """The next state (H,) from this layer's input ``x`` (in,) and the state ``h`` (H,):
        the input projection and the step together (one kernel call with numba)."""
        if self.backend == "numba":
            h_new = np.empty(self.H, np.float32)
            _gru_layer_step(np.ascontiguousarray(x, np.float32), self._k_W_ih, self._ih_transposed, self._b_gi, h,
                            self._k_W_hh, self._b_hn, self._gi, self._gh, h_new)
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
            _gru_run(np.ascontiguousarray(gi, np.float32), h, self._k_W_hh, self._b_hn, reverse, out)
            return out
        order = range(T - 1, -1, -1) if reverse else range(T)
        for s in order:
            h = self.step(gi[s], h)
            out[s] = h
        return out


class GRUStack:
    """All layers of a (unidirectional) ``nn.GRU`` stepped together at batch size 1, with the
    running sum and the newest output of the top layer: the incremental memory's state.

    With numba a step is one call (:func:`_gru_stack_step`); with NumPy it is the layers'
    :class:`GRUCell` steps in turn (the reference)."""

    def __init__(self, gru: nn.GRU, backend: str | None = None, weights: str = "float32"):
        self.cells = [GRUCell(gru, layer, backend, weights) for layer in range(gru.num_layers)]
        self.backend, self.H = self.cells[0].backend, self.cells[0].H
        if self.backend == "numba":
            c = self.cells
            self._W_ih = tuple(cell._k_W_ih for cell in c)
            self._ih_transposed = np.array([cell._ih_transposed for cell in c])
            self._W_hh = np.stack([cell._k_W_hh for cell in c])
            self._b_gi = np.stack([cell._b_gi for cell in c])
            self._b_hn = np.stack([cell._b_hn for cell in c])
        self.reset()

    def reset(self) -> None:
        self.h = np.zeros((len(self.cells), self.H), np.float32)
        self.total = np.zeros(self.H, np.float64)  # sum of the top layer's outputs
        self.last = np.zeros(self.H, np.float32)  # the top layer's newest output

    def step(self, x: np.ndarray) -> None:
        """Advance every layer by one input row ``x`` (in,)."""
        if self.backend == "numba":
            c = self.cells[0]
            _gru_stack_step(np.ascontiguousarray(x, np.float32), self._W_ih, self._ih_transposed, self._b_gi,
                            self._W_hh, self._b_hn, self.h, c._gi, c._gh, self.total, self.last)
            return
        for layer, cell in enumerate(self.cells):
            x = self.h[layer] = cell.layer_step(x, self.h[layer])
        self.last[:] = x
        self.total += x

    def pooled(self, t: int, mean_last: bool) -> np.ndarray:
        """h-bar (float32) after ``t`` steps: the mean of the top outputs [; the newest one]."""
        out = np.empty(2 * self.H if mean_last else self.H, np.float32)
        if self.backend == "numba":
            _pooled(self.total, t, self.last, mean_last, out)
        else:
            out[: self.H] = self.total / t
            if mean_last:
                out[self.H:] = self.last
        return out


class Head:
    """The projection head (Eq. 11-12) for batch-1 reads, with the weights of an encoder's
    ``ProjectionHead``: h-bar (pooled_dim,) -> (z, u, hidden), NumPy or one numba call.

    ``scales`` are the encoder config's ``z_scales``: the norms of z's two parts. A heading
    slot (``fc3``, ``fc4``) is read with NumPy after the main head, from h-bar or from
    ``slot_from`` (a ``slot_input: heading`` slot's last feature row heading)."""

    def __init__(self, head: nn.Module, backend: str | None = None, weights: str = "float32",
                 scales: tuple[float, float] = (1.0, 0.0)):
        backend = backend or DEFAULT_BACKEND
        check_weights(weights)
        self.backend = backend
        get = lambda m: _stored(m.weight.detach().cpu().numpy().astype(np.float32), weights)  # noqa: E731
        bias = lambda m: m.bias.detach().cpu().numpy().astype(np.float32)  # noqa: E731
        W1, W2 = get(head.fc1), get(head.fc2)
        self.b1, self.b2 = bias(head.fc1), bias(head.fc2)
        self.W1_T, self.W2_T = W1.T.copy(), W2.T.copy()  # (in, out): NumPy's operands
        self._k_W1, self._k_W2 = _kernel_operand(W1, weights), _kernel_operand(W2, weights)
        self.scale, self.slot_scale = np.float32(scales[0]), float(scales[1])
        fc3 = getattr(head, "fc3", None)
        self._slot = None if fc3 is None else (get(fc3).T.copy(), bias(fc3), get(head.fc4).T.copy(), bias(head.fc4))

    def __call__(self, pooled: np.ndarray, slot_from: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pooled = np.ascontiguousarray(pooled, np.float32)
        if self.backend == "numba":
            hidden, u, z = self._outputs()
            _head(pooled, self._k_W1, self.b1, self._k_W2, self.b2, self.scale, hidden, u, z)
        else:
            z, u, hidden = self._numpy(pooled)
        return (*self._with_slot(pooled if slot_from is None else slot_from, z, u), hidden)

    def of_stack(self, stack: GRUStack, t: int, mean_last: bool,
                 slot_from: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The outputs of an incremental memory after ``t`` steps, h-bar included: with
        numba one call for the mean-pool and the head (the read of every decision)."""
        if self.backend != "numba" or stack.backend != "numba":
            pooled = stack.pooled(t, mean_last)
            z, u, hidden = self(pooled, slot_from)
        else:
            pooled = np.empty(2 * stack.H if mean_last else stack.H, np.float32)
            hidden, u, z = self._outputs()
            _pooled_head(stack.total, t, stack.last, mean_last, self._k_W1, self.b1, self._k_W2, self.b2,
                         self.scale, pooled, hidden, u, z)
            z, u = self._with_slot(pooled if slot_from is None else slot_from, z, u)
        return {"z": z, "u": u, "hidden": hidden, "pooled": pooled}

    def _with_slot(self, into: np.ndarray, z: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(z, u) with the heading slot's part appended, if the head has one (``into``: what it reads)."""
        if self._slot is None:
            return z, u
        W3_T, b3, W4_T, b4 = self._slot
        v = np.maximum(np.asarray(into, np.float32) @ W3_T + b3, 0.0) @ W4_T + b4
        unit = v / (max(float(np.sqrt(v @ v)), 1e-12) / self.slot_scale)  # F.normalize's eps
        return np.concatenate([z, unit.astype(np.float32)]), np.concatenate([u, v])

    def _outputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fresh (hidden, u, z) arrays for the kernels to fill (a read's results outlive the next step)."""
        return np.empty(len(self.b1), np.float32), np.empty(len(self.b2), np.float32), np.empty(len(self.b2), np.float32)

    def _numpy(self, pooled: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        hidden = np.maximum(pooled @ self.W1_T + self.b1, 0.0)
        u = hidden @ self.W2_T + self.b2
        z = u / (max(float(np.sqrt(u @ u)), 1e-12) / float(self.scale))  # F.normalize's eps
        return z.astype(np.float32), u, hidden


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
