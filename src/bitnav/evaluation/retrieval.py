"""Exact nearest-neighbour retrieval metrics over a pool (Sec. IV-B, Eq. 18-19).

For each query the pool is every other trajectory; similarity is cosine (the embeddings
are L2-normalised) or negative Euclidean distance (for the end-pose baseline). Queries are
processed in chunks, so a pool of N needs about ``chunk * N * 4`` bytes at a time.

Metrics, averaged over queries, with n_pos the query's number of positives (9 in a group
of 10):

- ``recall@K``: positives in the top K divided by min(K, n_pos) (1.0 is perfect at every K);
- ``recall@K_paper``: Eq. (18) literally, divided by n_pos whatever K, so Recall@1 can reach
  at most 1/9 and Recall@5 at most 5/9;
- ``hit@K``: whether any positive is in the top K;
- ``precision@1`` and ``map@r`` (mean average precision at R = n_pos).
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import InputError


def retrieval_metrics(emb: np.ndarray | torch.Tensor, labels, ks=(1, 5, 9), metric: str = "cosine",
                      chunk: int = 1024) -> dict[str, float]:
    """Leave-one-out retrieval metrics of ``emb`` (N, D) with group ``labels`` (N,)."""
    x = torch.as_tensor(np.asarray(emb, dtype=np.float32))
    y = torch.from_numpy(np.array(labels, dtype=np.int64))  # a copy: labels may be a read-only Arrow view
    N = x.shape[0]
    if N < 2:
        raise InputError(f"the retrieval pool needs at least 2 trajectories, got {N}")
    n_pos_all = torch.bincount(y)[y] - 1  # (N,)
    valid = n_pos_all > 0
    if not valid.any():
        raise InputError("no query has a positive in the pool (every group has one member)")
    R = int(n_pos_all.max())
    kmax = min(max(max(ks), R), N - 1)
    sq = (x * x).sum(1) if metric == "euclidean" else None
    hits = {k: [] for k in ks}
    any_hit = {k: [] for k in ks}
    ap, p1 = [], []
    for s in range(0, N, chunk):
        q = x[s:s + chunk]
        if metric == "cosine":
            sim = q @ x.T  # (C, N)
        elif metric == "euclidean":
            sim = -(sq[s:s + chunk, None] - 2 * q @ x.T + sq[None, :])  # (C, N) negative squared distance
        else:
            raise ValueError(f"unknown metric {metric!r}")
        rows = torch.arange(q.shape[0])
        sim[rows, s + rows] = float("-inf")  # the query is not in its own pool
        top = sim.topk(kmax, dim=1).indices  # (C, kmax)
        rel = (y[top] == y[s:s + chunk, None]).float()  # (C, kmax) 1 where a positive
        n_pos = n_pos_all[s:s + chunk].float()
        for k in ks:
            kk = min(k, kmax)
            found = rel[:, :kk].sum(1)
            hits[k].append(found)
            any_hit[k].append((found > 0).float())
        p1.append(rel[:, 0])
        # AP@R: precision at each rank <= R where a positive sits, divided by R
        ranks = torch.arange(1, kmax + 1, dtype=torch.float32)
        within_r = (ranks[None, :] <= n_pos[:, None]).float()
        prec = rel.cumsum(1) / ranks[None, :]
        ap.append((prec * rel * within_r).sum(1) / n_pos.clamp(min=1))
    cat = lambda xs: torch.cat(xs)[valid]  # noqa: E731
    n_pos = n_pos_all[valid].float()
    out = {"queries": int(valid.sum()), "pool": N, "metric": metric}
    for k in ks:
        found = cat(hits[k])
        out[f"recall@{k}"] = float((found / torch.clamp(n_pos, max=k)).mean())
        out[f"recall@{k}_paper"] = float((found / n_pos).mean())
        out[f"hit@{k}"] = float(cat(any_hit[k]).mean())
    out["precision@1"] = float(cat(p1).mean())
    out["map@r"] = float(cat(ap).mean())
    return out
