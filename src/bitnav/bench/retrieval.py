"""Retrieval over a large pool: chunked exact search against the full similarity matrix.

Each variant runs in a fresh subprocess so its peak resident memory can be read on its own.
"""

from __future__ import annotations

import json
import subprocess
import sys

_CODE = r"""
import json, resource, sys, time
import numpy as np, torch
from bitnav.evaluation.retrieval import retrieval_metrics
n, mode = int(sys.argv[1]), sys.argv[2]
rng = np.random.default_rng(0)
y = np.repeat(np.arange(n // 10), 10)
x = rng.normal(size=(n // 10, 128)).astype(np.float32)[y] + rng.normal(size=(n, 128)).astype(np.float32)
x /= np.linalg.norm(x, axis=1, keepdims=True)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
if mode == "chunked":
    r9 = retrieval_metrics(x, y)["recall@9"]
else:  # the obvious alternative: one N x N similarity matrix
    xt = torch.from_numpy(x); sim = xt @ xt.T; sim.fill_diagonal_(float("-inf"))
    top = sim.topk(9, dim=1).indices; yt = torch.from_numpy(y)
    r9 = float((yt[top] == yt[:, None]).float().mean())
dt = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"seconds": dt, "extra_peak_mb": (peak - base) / 1024, "recall@9": r9}))
"""


def _one(n: int, mode: str) -> dict:
    r = subprocess.run([sys.executable, "-c", _CODE, str(n), mode], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def bench_retrieval(n: int = 36000, compare_full: bool = True) -> dict:
    out = {"pool": n, "chunked": _one(n, "chunked")}
    if compare_full:
        out["full_matrix"] = _one(n, "full")
        out["memory_ratio"] = round(out["full_matrix"]["extra_peak_mb"] / max(out["chunked"]["extra_peak_mb"], 1e-3), 1)
        out["time_ratio"] = round(out["full_matrix"]["seconds"] / out["chunked"]["seconds"], 2)
    return out
