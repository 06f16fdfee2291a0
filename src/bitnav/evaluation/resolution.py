"""Resolution of the memory: how close may two different paths end before z confuses them?

For every pair of paths of a split, the distance between their dead-reckoned end positions
(in each path's start frame, metres) is set against the cosine distance of their embeddings.
The yardstick is the embedding distance between two real executions of the *same* path (a
follower execution against the official actions): where the embeddings of two different
paths come as close as that, retrieval cannot tell them apart. ``resolution_m`` is the
smallest end distance from which the 10th percentile of the different-path distances
stays above the 95th percentile of the same-path distances.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..features.motion import end_pose
from ..models.encoder import TrajectoryEncoder
from ..plotting import pyplot, save_figure

EDGES_M = np.geomspace(0.05, 30.0, 25)


def _cosine_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return 1.0 - (a * b).sum(-1)


def resolution(encoder: TrajectoryEncoder, gallery, queries, output: str = "z", edges=EDGES_M) -> dict:
    """Different-path embedding distance by end distance, and the same-path yardstick.

    Args:
        gallery: the official actions of every path; queries: another execution of each.
    Returns:
        ``bins`` (lower edges, m), ``median``/``p10``/``p90`` of the different-path distance per
        bin (None where empty), ``pairs`` per bin, ``same_path_p50``/``same_path_p95`` and
        ``resolution_m``.
    """
    g = encoder.embed_actions(gallery, output=output)
    q = encoder.embed_actions(queries, output=output)
    same = _cosine_distance(g, q)  # (P,)
    pos = end_pose(gallery)[:, :2].astype(np.float64)
    i, j = np.triu_indices(len(gallery), 1)
    end_d = np.linalg.norm(pos[i] - pos[j], axis=1)  # (pairs,)
    emb_d = _cosine_distance(g[i], g[j])
    yard = float(np.percentile(same, 95))
    rows = {"bins": edges[:-1].tolist(), "median": [], "p10": [], "p90": [], "pairs": []}
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (end_d >= lo) & (end_d < hi)
        rows["pairs"].append(int(sel.sum()))
        for k, p in (("median", 50), ("p10", 10), ("p90", 90)):
            rows[k].append(float(np.percentile(emb_d[sel], p)) if sel.any() else None)
    resolved = None
    for lo, p10 in zip(rows["bins"][::-1], rows["p10"][::-1]):  # from far to near, while separated
        if p10 is None:
            continue
        if p10 <= yard:
            break
        resolved = lo
    return {**rows, "output": output, "same_path_p50": float(np.median(same)), "same_path_p95": yard,
            "resolution_m": resolved, "paths": len(gallery),
            "confusable_pairs": int(((emb_d <= yard) & (end_d > 0.5)).sum())}


def plot_resolution(results: dict[str, dict], path: str | Path, title: str) -> None:
    """One band per encoder: different-path distance (median, 10-90%) against end distance."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.0), dpi=120)
    for k, (name, r) in enumerate(results.items()):
        x = np.array(r["bins"]) * np.sqrt(EDGES_M[1] / EDGES_M[0])  # bin centres (geometric)
        ok = np.array([m is not None for m in r["median"]])
        med = np.array([m if m is not None else np.nan for m in r["median"]])
        lo = np.array([m if m is not None else np.nan for m in r["p10"]])
        hi = np.array([m if m is not None else np.nan for m in r["p90"]])
        line, = ax.plot(x[ok], med[ok], marker="o", ms=3,
                        label=f"{name}: different paths (resolution {r['resolution_m'] or float('nan'):.2g} m)")
        ax.fill_between(x[ok], lo[ok], hi[ok], color=line.get_color(), alpha=0.15)
        ax.axhline(r["same_path_p95"], color=line.get_color(), ls="--", lw=1,
                   label=f"{name}: same path, two executions (95th pct.)")
    ax.set_xscale("log")
    ax.set_xlabel("distance between the two paths' end positions (m, start frame)")
    ax.set_ylabel(f"embedding cosine distance ({next(iter(results.values()))['output']})")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.set_ylim(bottom=0.0)
    ax.legend(fontsize=6, loc="lower right")
    save_figure(fig, path)
