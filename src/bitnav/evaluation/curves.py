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
    """Train loss by step (left) and validation loss and ``metric`` by step (right).

    ``metric`` may name several validation columns, comma separated (an alignment run's
    ``q1,q2,mean``); runs without a validation loss plot them on one axis.
    """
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
    names = [m.strip() for m in metric.split(",") if m.strip()]
    if val and "infonce" not in val[0]:  # alignment: accuracies only
        missing = [m for m in names if m not in val[0]]
        if missing:
            raise InputError(f"{run_dir}: no validation column {missing[0]!r} (have {', '.join(sorted(val[0]))})")
        for m in names:
            b.plot([r["step"] for r in val], [r[m] for r in val], "o-", label=f"val {m}")
        b.set_xlabel("optimiser step")
        b.set_ylabel("validation accuracy")
        b.set_ylim(0, 1.02)
        b.legend(fontsize=8)
        b.grid(alpha=0.3)
    elif val:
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
