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
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    rows = []
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a metrics file ({e})") from None
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(f"{path}:{n}: not a JSON line ({e})") from None
        if not isinstance(row, dict) or not isinstance(row.get("step"), (int, float)):
            raise InputError(f"{path}:{n}: not a metrics row (a JSON object with a 'step')")
        if row.get("split") == "train" and not isinstance(row.get("loss"), (int, float)):
            raise InputError(f"{path}:{n}: a train row without a 'loss'")
        rows.append(row)
    return rows


def plot_curve(run_dir: str | Path, out: str | Path, metric: str = "recall@9") -> dict:
    """Train loss by step (left) and validation loss and ``metric`` by step (right).

    ``metric`` may name several validation columns, comma separated (an alignment run's
    ``q1,q2,mean``); runs without a validation loss plot them on one axis.
    """
    rows = read_metrics(run_dir)
    train = [r for r in rows if r.get("split") == "train"]
    val = [r for r in rows if r.get("split") == "val"]
    if not train:
        raise InputError(f"{Path(run_dir) / 'metrics.jsonl'}: no train rows to plot")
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
        if metric not in val[0]:
            have = sorted(k for k in val[0] if k not in ("split", "step"))
            raise InputError(f"{run_dir}: no validation column {metric!r} (have {', '.join(have)})")
        steps = [r["step"] for r in val]
        if "infonce" in val[0]:
            b.plot(steps, [r["infonce"] for r in val], "o-", color="tab:red", label="val InfoNCE")
            b.set_ylabel("val InfoNCE", color="tab:red")
        b2 = b.twinx()
        b2.plot(steps, [r[metric] for r in val], "s-", color="tab:green", label=f"val {metric}")
        b2.set_ylabel(f"val {metric}", color="tab:green")
        b.set_xlabel("optimiser step")
        b.grid(alpha=0.3)
    save_figure(fig, out)
    return {"train_rows": len(train), "val_rows": len(val), "out": str(out),
            "last_val": val[-1] if val else None}
