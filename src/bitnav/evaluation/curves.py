"""Training curves from a run folder's metrics.jsonl."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from ..plotting import pyplot, save_figure


def read_metrics(run_dir: str | Path) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        raise InputError(f"{run_dir}: no metrics.jsonl (not a training run folder)")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_curve(run_dir: str | Path, out: str | Path, metric: str = "recall@9") -> dict:
    """Train loss by step (left) and validation loss and ``metric`` by step (right)."""
    rows = read_metrics(run_dir)
    train = [r for r in rows if r.get("split") == "train"]
    val = [r for r in rows if r.get("split") == "val"]
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4), dpi=120)
    a.plot([r["step"] for r in train], [r["loss"] for r in train], lw=0.6, alpha=0.5, label="batch")
    a.plot([r["step"] for r in train], [r.get("loss_ema", r["loss"]) for r in train], lw=1.5, label="moving average")
    a.set_xlabel("optimiser step")
    a.set_ylabel("train loss")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)
    if val:
        steps = [r["step"] for r in val]
        if "infonce" in val[0]:
            b.plot(steps, [r["infonce"] for r in val], "o-", color="tab:red", label="val InfoNCE")
            b.set_ylabel("val InfoNCE", color="tab:red")
        b2 = b.twinx()
        if metric in val[0]:
            b2.plot(steps, [r[metric] for r in val], "s-", color="tab:green", label=f"val {metric}")
            b2.set_ylabel(f"val {metric}", color="tab:green")
        b.set_xlabel("optimiser step")
        b.grid(alpha=0.3)
    save_figure(fig, out)
    return {"train_rows": len(train), "val_rows": len(val), "out": str(out),
            "last_val": val[-1] if val else None}
