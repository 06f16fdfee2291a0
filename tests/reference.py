"""Independent, explicit-loop references used by the tests (deliberately naive)."""

import math

import numpy as np


def motion_features_loop(actions, d=0.25, alpha_deg=15.0):
    """Eq. (3)-(6) step by step: 7-D [c_x, c_y, sin, cos, d_theta, f_fwd, f_turn]."""
    alpha = math.radians(alpha_deg)
    cx = cy = theta = 0.0
    rows = []
    for a in actions:
        dth = alpha if a == 2 else (-alpha if a == 3 else 0.0)
        theta += dth
        if a == 1:
            cx += d * math.cos(theta)
            cy += d * math.sin(theta)
        rows.append([cx, cy, math.sin(theta), math.cos(theta), dth, float(a == 1), float(a in (2, 3))])
    return np.array(rows)



def naive_retrieval_metrics(emb, labels, ks=(1, 5, 9), metric: str = "cosine") -> dict[str, float]:
    """Loop-per-query reference of ``bitnav.evaluation.retrieval.retrieval_metrics``."""
    x = np.asarray(emb, dtype=np.float64)
    y = np.asarray(labels)
    res = {f"recall@{k}": [] for k in ks} | {f"recall@{k}_paper": [] for k in ks} | {f"hit@{k}": [] for k in ks}
    res["precision@1"], res["map@r"] = [], []
    for i in range(len(x)):
        n_pos = int((y == y[i]).sum() - 1)
        if n_pos == 0:
            continue
        if metric == "cosine":
            sim = x @ x[i]
        else:
            sim = -((x - x[i]) ** 2).sum(1)
        sim[i] = -np.inf
        order = np.argsort(-sim, kind="stable")
        rel = (y[order] == y[i]).astype(float)
        for k in ks:
            res[f"recall@{k}"].append(rel[:k].sum() / min(k, n_pos))
            res[f"recall@{k}_paper"].append(rel[:k].sum() / n_pos)
            res[f"hit@{k}"].append(float(rel[:k].sum() > 0))
        res["precision@1"].append(rel[0])
        prec = np.cumsum(rel[:n_pos]) / np.arange(1, n_pos + 1)
        res["map@r"].append((prec * rel[:n_pos]).sum() / n_pos)
    return {k: float(np.mean(v)) for k, v in res.items()}

