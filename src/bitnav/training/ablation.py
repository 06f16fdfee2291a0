"""The ablation grid of Sec. IV-A/B: feature set x architecture, at a fixed step budget.

Every cell trains with the same optimiser, schedule, seed, batches and step budget, then
is evaluated on the same validation groups (test InfoNCE loss and Recall@K). Outputs in
the ablation folder: one run folder per cell, ``ablation.json``, ``ablation.md`` and two
figures: ``arch_loss.png`` (test loss by architecture, Fig. 3) and
``feature_recall.png`` (Recall@K by feature set for the Bi-GRU, Fig. 5).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

from ..errors import InputError
from ..io import write_json, write_text
from ..models.config import ARCHS, EncoderConfig
from ..plotting import pyplot, save_figure
from .config import TrainConfig, load_yaml, pop_encoder_options

log = logging.getLogger(__name__)
FEATURE_ORDER = ("2d", "3d", "5d", "7d")


def grid_base_config(data: str, val: str, steps: int = 300, val_max_groups: int | None = 300,
                     config_yaml: str | None = None, threads: int | None = None, progress: bool = True) -> TrainConfig:
    """The shared configuration of an ablation grid: ``steps`` optimiser steps a cell (a short
    warm-up, checkpoints every 100 steps, length buckets), options of ``config_yaml`` on top
    of the defaults; validation on the first ``val_max_groups`` groups."""
    d = load_yaml(config_yaml) if config_yaml else {}
    enc = EncoderConfig.from_dict({**EncoderConfig().to_dict(), **pop_encoder_options(d, config_yaml)})
    d.update(data=data, val=val, max_steps=steps, val_max_groups=val_max_groups,
             epochs=d.get("epochs", 1000), warmup_steps=d.get("warmup_steps", min(50, steps // 5)),
             checkpoint_every=d.get("checkpoint_every", 100), length_buckets=d.get("length_buckets", 8),
             progress=progress)
    if threads:
        d["threads"] = threads
    return TrainConfig.from_dict({**d, "encoder": enc})  # an unknown YAML key is one line, not a TypeError


def run_grid(base: TrainConfig, out: str | Path, features=FEATURE_ORDER, archs=ARCHS, resume: bool = True) -> dict:
    """Train and evaluate every (feature set, architecture) cell; cells already finished
    (``results.json`` present) are read back, so an interrupted grid continues."""
    from .loop import train

    out = Path(out)
    for what, path in (("--data", base.data), ("--val", base.val)):
        if path and not Path(path).is_file():  # before the grid folder is made: a failed start leaves nothing
            raise InputError(f"{what} {path}: file not found")
    out.mkdir(parents=True, exist_ok=True)
    cells = []
    for fs in features:
        for arch in archs:
            run_dir = out / f"{arch}_{fs}"
            cfg = copy.deepcopy(base)
            cfg.encoder = replace(base.encoder, arch=arch, feature_set=fs)
            cfg.out = str(run_dir)
            done = run_dir / "results.json"
            t0 = time.perf_counter()
            if resume and done.exists() and json.loads(done.read_text()).get("best"):
                summary = json.loads(done.read_text())
            else:
                partial = resume and (run_dir / "checkpoints" / "latest.json").exists()
                summary = train(cfg, resume=partial, force=not partial)
            best = summary["best"] or {}
            cells.append({"features": fs, "arch": arch, "steps": summary["global_step"],
                          "train_seconds": summary["train_seconds"], "wall_seconds": round(time.perf_counter() - t0, 1),
                          **{k: best.get(k) for k in ("infonce", "recall@1", "recall@5", "recall@9",
                                                     "recall@1_paper", "recall@5_paper", "recall@9_paper",
                                                     "map@r", "precision@1")}})
            log.info("ablation %s/%s: loss %.4f R@9 %.4f", arch, fs, best.get("infonce", float("nan")),
                     best.get("recall@9", float("nan")))
    result = {"config": base.to_dict(), "cells": cells}
    write_json(out / "ablation.json", result)
    write_text(out / "ablation.md", markdown_table(cells))
    plot_ablation(cells, out)
    return result


def markdown_table(cells: list[dict]) -> str:
    lines = ["| features | arch | test InfoNCE | R@1 | R@5 | R@9 | MAP@R | train s |",
             "|---|---|---|---|---|---|---|---|"]
    for c in cells:
        f = lambda k: "-" if c.get(k) is None else f"{c[k]:.4f}"  # noqa: E731
        lines.append(f"| {c['features']} | {c['arch']} | {f('infonce')} | {f('recall@1')} | {f('recall@5')} | "
                     f"{f('recall@9')} | {f('map@r')} | {c['train_seconds']:.0f} |")
    return "\n".join(lines) + "\n"


def plot_ablation(cells: list[dict], out: Path) -> None:
    plt = pyplot()
    import numpy as np

    feats = [f for f in FEATURE_ORDER if any(c["features"] == f for c in cells)]
    archs = [a for a in ARCHS if any(c["arch"] == a for c in cells)]
    get = {(c["features"], c["arch"]): c for c in cells}

    fig, ax = plt.subplots(figsize=(6.5, 3.8), dpi=120)
    w = 0.8 / max(1, len(feats))
    for i, fs in enumerate(feats):
        vals = [get.get((fs, a), {}).get("infonce") or np.nan for a in archs]
        ax.bar(np.arange(len(archs)) + i * w, vals, w, label=fs)
    ax.set_xticks(np.arange(len(archs)) + w * (len(feats) - 1) / 2)
    ax.set_xticklabels(archs)
    ax.set_ylabel("test InfoNCE loss (lower is better)")
    ax.axhline(np.log(9), color="gray", ls=":", lw=1, label="log 9 (floor)")
    losses = [c["infonce"] for c in cells if c.get("infonce") is not None]
    if losses:  # the differences live just above the floor
        ax.set_ylim(min(np.log(9), min(losses)) - 0.05, max(losses) + 0.05)
    ax.set_title("Architecture comparison")
    ax.legend(fontsize=7, title="features", title_fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    save_figure(fig, out / "arch_loss.png")

    arch = "bigru" if "bigru" in archs else archs[0]
    fig, ax = plt.subplots(figsize=(6.5, 3.8), dpi=120)
    ks = ("recall@1", "recall@5", "recall@9")
    w = 0.8 / len(ks)
    for i, k in enumerate(ks):
        vals = [get.get((fs, arch), {}).get(k) or np.nan for fs in feats]
        ax.bar(np.arange(len(feats)) + i * w, vals, w, label=k)
    ax.set_xticks(np.arange(len(feats)) + w)
    ax.set_xticklabels(feats)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("Recall@K (normalised)")
    ax.set_title(f"Retrieval by feature set ({arch})")
    ax.legend(fontsize=7, loc="upper left")
    save_figure(fig, out / "feature_recall.png")
