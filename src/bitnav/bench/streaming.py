"""Streaming memory latency per step at several t, against re-encoding the prefix."""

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
        gru.head_outputs((total / (s + 1))[None])
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_streaming(ts=(10, 124, 1000), repeats: int = 5, seed: int = 0, bigru: TrajectoryEncoder | None = None,
                    gru: TrajectoryEncoder | None = None, threads: int = 1) -> dict:
    """Latency per decision step (milliseconds). Batch-1 recurrences gain nothing from more
    threads and lose to their synchronisation, so this runs on ``threads`` (default 1)."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = _bench(ts, repeats, seed, bigru, gru)
    finally:
        torch.set_num_threads(before)
    out["threads"] = threads
    return out


def _bench(ts, repeats, seed, bigru, gru) -> dict:
    torch.manual_seed(seed)
    bigru = (bigru or TrajectoryEncoder(EncoderConfig())).eval()
    gru = (gru or TrajectoryEncoder(EncoderConfig(arch="gru"))).eval()
    actions = random_trajectories(1, seed, max(ts) + repeats, max(ts) + repeats)[0]
    stock = bigru.backbone.to_torch_gru().eval()
    out = {"exact_bigru_ms": {}, "reencode_nn_gru_ms": {}, "incremental_gru_ms": {}, "incremental_nn_gru_ms": {}}
    exact, inc = TrajectoryMemory(bigru, "exact"), TrajectoryMemory(gru, "incremental")
    for t in ts:
        out["exact_bigru_ms"][t] = round(1000 * _step_latency(exact, actions, t, repeats), 3)
        out["incremental_gru_ms"][t] = round(1000 * _step_latency(inc, actions, t, repeats), 3)
        out["incremental_nn_gru_ms"][t] = round(1000 * _nn_gru_step_latency(gru, actions, t, repeats), 3)
        x = torch.from_numpy(bigru.featurize([actions[:t]])[0].numpy())
        with torch.no_grad():
            ts_ = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                stock(x)  # re-encode the whole prefix with the stock bidirectional GRU
                ts_.append(time.perf_counter() - t0)
        out["reencode_nn_gru_ms"][t] = round(1000 * float(np.median(ts_)), 3)
    out["exact_speedup_vs_reencode"] = {t: round(out["reencode_nn_gru_ms"][t] / out["exact_bigru_ms"][t], 2) for t in ts}
    out["incremental_speedup_vs_nn_gru"] = {
        t: round(out["incremental_nn_gru_ms"][t] / out["incremental_gru_ms"][t], 2) for t in ts}
    out["incremental_flatness"] = round(out["incremental_gru_ms"][max(ts)] / out["incremental_gru_ms"][min(ts)], 2)
    return out
