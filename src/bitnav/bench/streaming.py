"""Streaming memory latency per step at several t, against re-encoding the prefix.

The memory's rows use its default GRU backend (numba kernels when installed); the
``*_numpy_ms`` rows are the same memory with the NumPy kernels and the ``*_fp16_ms`` rows
with half-precision weights (``weights="float16"``), in the same process, beside the
largest z difference that half precision makes on the same path. The
incremental rows also run at ``incremental_ts`` (default up to t = 10,000), where only
their flatness is in question.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..data.procedural import random_trajectories
from ..memory import TrajectoryMemory
from ..models import EncoderConfig, TrajectoryEncoder


def _step_latency(mem: TrajectoryMemory, actions, at: int, repeats: int) -> float:
    """Mean seconds of step()+embedding() over ``repeats`` steps starting at step ``at``."""
    mem.reset()
    for a in actions[: at - 1]:
        mem.step(int(a))
    if mem.t:
        mem.embedding()  # warm: the first read loads the compiled kernels
    times = []
    for a in actions[at - 1: at - 1 + repeats]:
        t0 = time.perf_counter()
        mem.step(int(a))
        mem.embedding()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


@torch.no_grad()
def _nn_gru_step_latency(gru: TrajectoryEncoder, actions, at: int, repeats: int) -> float:
    """The obvious incremental loop: one ``nn.GRU`` call per step with its state, a running
    sum of outputs and the head, all in torch (features precomputed, so only the model counts)."""
    x = gru.featurize([actions[: at - 1 + repeats]])[0]  # (1, T, F)
    rnn, h, total = gru.backbone.rnn, None, None
    for s in range(at - 1):
        y, h = rnn(x[:, s:s + 1], h)
        total = y[0, 0] if total is None else total + y[0, 0]
    times = []
    for s in range(at - 1, at - 1 + repeats):
        t0 = time.perf_counter()
        y, h = rnn(x[:, s:s + 1], h)
        total = y[0, 0] if total is None else total + y[0, 0]
        pooled = total / (s + 1)
        if gru.config.pooling == "mean_last":
            pooled = torch.cat([pooled, y[0, 0]])
        gru.head_outputs(pooled[None], gru.slot_from(x[:, s:s + 1], torch.ones(1, dtype=torch.long)))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _z_diff(enc: TrajectoryEncoder, mode: str, actions, at) -> float:
    """max |z| difference between the float16-weight and the float32 memory, read at each t of ``at``."""
    full, half = TrajectoryMemory(enc, mode), TrajectoryMemory(enc, mode, weights="float16")
    worst = 0.0
    for t, a in enumerate(actions, 1):
        full.step(int(a))
        half.step(int(a))
        if t in at:
            worst = max(worst, float((full.embedding() - half.embedding()).abs().max()))
    return round(worst, 6)


def bench_streaming(ts=(10, 124, 1000), repeats: int = 5, seed: int = 0, bigru: TrajectoryEncoder | None = None,
                    gru: TrajectoryEncoder | None = None, threads: int = 1, incremental_ts=(10_000,)) -> dict:
    """Latency per decision step (milliseconds). Batch-1 recurrences gain nothing from more
    threads and lose to their synchronisation, so this runs on ``threads`` (default 1)."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = _bench(ts, repeats, seed, bigru, gru, tuple(incremental_ts))
    finally:
        torch.set_num_threads(before)
    out["threads"] = threads
    return out


def _bench(ts, repeats, seed, bigru, gru, incremental_ts) -> dict:
    torch.manual_seed(seed)
    bigru = (bigru or TrajectoryEncoder(EncoderConfig())).eval()
    gru = (gru or TrajectoryEncoder(EncoderConfig(arch="gru"))).eval()
    longest = max(ts + incremental_ts) + repeats
    actions = random_trajectories(1, seed, longest, longest)[0]
    stock = bigru.backbone.to_torch_gru().eval()
    out = {"exact_bigru_ms": {}, "exact_bigru_fp16_ms": {}, "exact_bigru_numpy_ms": {}, "reencode_nn_gru_ms": {},
           "incremental_gru_ms": {}, "incremental_gru_fp16_ms": {}, "incremental_gru_numpy_ms": {},
           "incremental_nn_gru_ms": {}}
    exact, inc = TrajectoryMemory(bigru, "exact"), TrajectoryMemory(gru, "incremental")
    out["backend"] = exact._cells[0]["fwd"].backend
    exact_np = TrajectoryMemory(bigru, "exact", backend="numpy")
    inc_np = TrajectoryMemory(gru, "incremental", backend="numpy")
    exact16 = TrajectoryMemory(bigru, "exact", weights="float16")
    inc16 = TrajectoryMemory(gru, "incremental", weights="float16")
    for t in sorted(set(ts + incremental_ts)):
        out["incremental_gru_ms"][t] = round(1000 * _step_latency(inc, actions, t, repeats), 3)
        out["incremental_gru_fp16_ms"][t] = round(1000 * _step_latency(inc16, actions, t, repeats), 3)
        out["incremental_gru_numpy_ms"][t] = round(1000 * _step_latency(inc_np, actions, t, repeats), 3)
        out["incremental_nn_gru_ms"][t] = round(1000 * _nn_gru_step_latency(gru, actions, t, repeats), 3)
    for t in ts:
        out["exact_bigru_ms"][t] = round(1000 * _step_latency(exact, actions, t, repeats), 3)
        out["exact_bigru_fp16_ms"][t] = round(1000 * _step_latency(exact16, actions, t, repeats), 3)
        out["exact_bigru_numpy_ms"][t] = round(1000 * _step_latency(exact_np, actions, t, repeats), 3)
        x = torch.from_numpy(bigru.featurize([actions[:t]])[0].numpy())
        with torch.no_grad():
            ts_ = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                stock(x)  # re-encode the whole prefix with the stock bidirectional GRU
                ts_.append(time.perf_counter() - t0)
        out["reencode_nn_gru_ms"][t] = round(1000 * float(np.median(ts_)), 3)
    out["exact_speedup_vs_reencode"] = {t: round(out["reencode_nn_gru_ms"][t] / out["exact_bigru_ms"][t], 2) for t in ts}
    out["exact_speedup_vs_numpy"] = {t: round(out["exact_bigru_numpy_ms"][t] / out["exact_bigru_ms"][t], 2) for t in ts}
    inc_t = sorted(out["incremental_gru_ms"])
    out["incremental_speedup_vs_nn_gru"] = {
        t: round(out["incremental_nn_gru_ms"][t] / out["incremental_gru_ms"][t], 2) for t in inc_t}
    out["incremental_speedup_vs_numpy"] = {
        t: round(out["incremental_gru_numpy_ms"][t] / out["incremental_gru_ms"][t], 2) for t in inc_t}
    # what half-precision weights cost in agreement: max |z_fp16 - z_fp32| over the reads of a path
    out["fp16_max_abs_z_diff"] = {"exact_bigru": _z_diff(bigru, "exact", actions[: max(ts)], ts),
                                  "incremental_gru": _z_diff(gru, "incremental", actions[: max(ts + incremental_ts)],
                                                             ts + incremental_ts)}
    # max over min t, as before, now over all incremental t (up to 10,000 by default)
    out["incremental_flatness"] = round(out["incremental_gru_ms"][inc_t[-1]] / out["incremental_gru_ms"][inc_t[0]], 2)
    return out


def memory_costs(encoders: dict[str, TrajectoryEncoder], ts=(10, 124, 1000), window: int = 124, repeats: int = 5,
                 seed: int = 0, threads: int = 1) -> dict:
    """The streaming memory's cost per decision step (milliseconds, step + read) of each
    encoder, by name: the exact mode at each t, the incremental mode where the encoder is
    causal (gru, lstm: O(1) a step), and otherwise the exact mode over the last ``window``
    steps (O(window)); beside the obvious alternative, the encoder's own forward over the
    whole prefix at each step. Also its parameters."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        longest = max(ts) + repeats
        actions = random_trajectories(1, seed, longest, longest)[0]
        out = {"ts": list(ts), "window": window, "threads": threads, "encoders": {}}
        for name, enc in encoders.items():
            enc = enc.eval()
            arch = enc.config.arch
            row = {"arch": arch, "parameters": sum(p.numel() for p in enc.parameters()),
                   "exact_ms": {}, "reencode_ms": {}}
            causal = arch in ("gru", "lstm")
            row["incremental_ms" if causal else "window_ms"] = {}
            exact = TrajectoryMemory(enc, "exact")
            other = TrajectoryMemory(enc, "incremental") if causal else TrajectoryMemory(enc, "exact", window=window)
            for t in ts:
                row["exact_ms"][t] = round(1000 * _step_latency(exact, actions, t, repeats), 3)
                row["incremental_ms" if causal else "window_ms"][t] = round(
                    1000 * _step_latency(other, actions, t, repeats), 3)
                row["reencode_ms"][t] = round(1000 * _reencode_latency(enc, actions, t, repeats), 3)
            out["encoders"][name] = row
        return out
    finally:
        torch.set_num_threads(before)


@torch.no_grad()
def _reencode_latency(enc: TrajectoryEncoder, actions, t: int, repeats: int) -> float:
    """Median seconds of featurising the prefix 1..t and running the encoder over it."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        x, lengths = enc.featurize([actions[:t]])
        enc(x, lengths)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))
