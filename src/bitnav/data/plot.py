"""Draw one group's variants on the plane."""

from __future__ import annotations

import os

import numpy as np

from ..errors import InputError
from ..features.motion import integrate_actions
from ..plotting import pyplot, save_figure
from .groups import GroupTable


def plot_group(table: GroupTable, group: int, out: str | os.PathLike, title: str | None = None) -> dict:
    """Save a PNG of every trajectory of ``group`` in the start's local frame.

    Returns a small summary: the variants drawn, their lengths and end positions.
    """
    plt = pyplot()

    idx = np.flatnonzero(table.group_id == group)
    if idx.size == 0:
        raise InputError(f"group {group} is not in the file (groups 0 to {int(table.group_id.max())})")
    fig, ax = plt.subplots(figsize=(6, 6), dpi=120)
    ends, lengths = [], []
    cmap = plt.get_cmap("tab10")
    for n, i in enumerate(idx):
        c = np.vstack([[0.0, 0.0], integrate_actions(table.actions[i]).c])  # (T+1, 2)
        v = int(table.variant[i])
        label = f"v{v} ({len(table.actions[i])} steps)" + (" source" if v == 0 else "")
        ax.plot(c[:, 0], c[:, 1], lw=2.2 if v == 0 else 1.2, color=cmap(n % 10),
                alpha=1.0 if v == 0 else 0.75, label=label, zorder=3 if v == 0 else 2)
        ends.append(c[-1].tolist())
        lengths.append(len(table.actions[i]))
    ax.scatter([0], [0], marker="o", s=90, color="black", zorder=5, label="start")
    end = np.mean(ends, axis=0)
    ax.scatter([end[0]], [end[1]], marker="*", s=220, color="gold", edgecolor="black", zorder=5, label="end")
    ax.annotate("", xy=(0.6, 0), xytext=(0, 0), arrowprops=dict(arrowstyle="->", lw=1.5))
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("c_x (m), start heading along +x")
    ax.set_ylabel("c_y (m)")
    src = table.source_id[idx[0]] if table.source_id else ""
    ax.set_title(title or f"group {group} (path {src}): {idx.size} trajectories")
    ax.legend(fontsize=7, loc="best")
    save_figure(fig, out)
    return {"group": group, "variants": [int(table.variant[i]) for i in idx], "lengths": lengths,
            "end_positions": ends, "out": str(out)}
