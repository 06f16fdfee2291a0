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


def cell_name(arch: str, features: str, seed: int | None = None) -> str:
    """A cell's run folder in the grid folder (``gru_7d``; with a seed, ``gru_7d_s1``)."""
    return f"{arch}_{features}" if seed is None else f"{arch}_{features}_s{seed}"


def run_grid(base: TrainConfig, out: str | Path, features=FEATURE_ORDER, archs=ARCHS, resume: bool = True,
             seeds=(None,)) -> dict:
    """Train and evaluate every (feature set, architecture, seed) cell; cells already finished
    (``results.json`` present) are read back, so an interrupted grid continues. A seed of
    None keeps the base config's (folders without a seed suffix). The tables and figures
    are drawn from every cell the folder holds (:func:`grid_report`)."""
    from .loop import train

    out = Path(out)
    for what, path in (("--data", base.data), ("--val", base.val)):
        if path and not Path(path).is_file():  # before the grid folder is made: a failed start leaves nothing
            raise InputError(f"{what} {path}: file not found")
    out.mkdir(parents=True, exist_ok=True)
    for seed in seeds:
        for fs in features:
            for arch in archs:
                run_dir = out / cell_name(arch, fs, seed)
                cfg = copy.deepcopy(base)
                cfg.encoder = replace(base.encoder, arch=arch, feature_set=fs)
                cfg.out = str(run_dir)
                if seed is not None:
                    cfg.seed = seed
                done = run_dir / "results.json"
                if resume and done.exists() and json.loads(done.read_text()).get("best"):
                    continue
                partial = resume and (run_dir / "checkpoints" / "latest.json").exists()
                summary = train(cfg, resume=partial, force=not partial)
                best = summary["best"] or {}
                log.info("ablation %s: loss %.4f R@9 %.4f (best at step %s of %s)", run_dir.name,
                         best.get("infonce", float("nan")), best.get("recall@9", float("nan")),
                         summary.get("best_step"), summary["global_step"])
    return grid_report(out, base)


def read_cells(out: str | Path) -> list[dict]:
    """Every finished cell of a grid folder: its figures at the best validation, steps and times."""
    cells = []
    for done in sorted(Path(out).glob("*/results.json")):
        summary = json.loads(done.read_text())
        best, cfg = summary.get("best") or {}, summary["config"]
        stored = json.loads((done.parent / "config.json").read_text()) if (done.parent / "config.json").exists() else {}
        seconds = summary["train_seconds"]
        cells.append({"cell": done.parent.name, "features": cfg["encoder"]["feature_set"], "arch": cfg["encoder"]["arch"],
                      "seed": cfg["seed"], "steps": summary["global_step"], "best_step": summary.get("best_step"),
                      "stopped_early": summary.get("stopped_early", False), "train_seconds": seconds,
                      "parameters": stored.get("parameters"),
                      "timesteps_per_second": summary.get("timesteps_per_second"),
                      **{k: v for k, v in best.items() if k in METRICS or k.startswith("cross_source/")}})
    return cells


METRICS = ("infonce", "recall@1", "recall@5", "recall@9", "recall@1_paper", "recall@5_paper", "recall@9_paper",
           "map@r", "precision@1")


def grid_report(out: str | Path, base: TrainConfig | None = None, costs: dict | None = None) -> dict:
    """ablation.json, ablation.md and the figures, from every finished cell in ``out``;
    ``costs``: the memory's cost per step of each architecture
    (:func:`bitnav.bench.streaming.memory_costs`), tabled beside the cells' training speed."""
    out = Path(out)
    cells = read_cells(out)
    if not cells:
        raise InputError(f"{out}: no finished cell (no */results.json)")
    result = {"config": base.to_dict() if base is not None else None, "cells": cells,
              "summary": summarise(cells), **({"costs": costs} if costs else {})}
    write_json(out / "ablation.json", result)
    write_text(out / "ablation.md", markdown_table(cells)
               + ("\n" + summary_table(result["summary"]) if any(c["seed"] != cells[0]["seed"] for c in cells) else "")
               + ("\n" + cost_table(cells, costs) if costs else ""))
    plot_ablation(cells, out)
    plot_curves(out, cells)
    return result


def summarise(cells: list[dict]) -> list[dict]:
    """Mean, standard deviation and range over seeds of each (feature set, architecture)."""
    import numpy as np

    rows = []
    keys = sorted({(c["features"], c["arch"]) for c in cells}, key=lambda k: (FEATURE_ORDER.index(k[0])
                                                                             if k[0] in FEATURE_ORDER else 9, k[1]))
    for fs, arch in keys:
        mine = [c for c in cells if (c["features"], c["arch"]) == (fs, arch)]
        row = {"features": fs, "arch": arch, "seeds": sorted(c["seed"] for c in mine)}
        for k in ("infonce", "recall@1", "recall@5", "recall@9", "map@r", "cross_source/min", "train_seconds",
                  "best_step"):
            v = np.array([c[k] for c in mine if c.get(k) is not None], float)
            if v.size:
                row[k] = {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else None,
                          "min": float(v.min()), "max": float(v.max())}
        rows.append(row)
    return rows


def summary_table(rows: list[dict]) -> str:
    def cell(r, k, d=4):
        v = r.get(k)
        if v is None:
            return "-"
        return f"{v['mean']:.{d}f}" + (f" ± {v['sd']:.{d}f}" if v["sd"] is not None else "")

    lines = ["Over seeds (mean ± sd):", "", "| features | arch | seeds | test InfoNCE | R@9 | MAP@R | cross-source min |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['features']} | {r['arch']} | {len(r['seeds'])} | {cell(r, 'infonce')} | {cell(r, 'recall@9')} | "
                     f"{cell(r, 'map@r')} | {cell(r, 'cross_source/min', 3)} |")
    return "\n".join(lines) + "\n"


def cost_table(cells: list[dict], costs: dict) -> str:
    """Per architecture: parameters, training timesteps a second (mean over its cells), and
    the streaming memory's milliseconds a step: the O(1) incremental mode of a causal encoder
    or the windowed exact mode of the others, the exact mode, and re-encoding the prefix."""
    import numpy as np

    ts, w = costs["ts"], costs["window"]
    lines = [f"Cost per architecture (memory: ms per step + read at t = {', '.join(map(str, ts))}; "
             f"{costs['threads']} thread):", "",
             "| arch | parameters | train timesteps/s | O(1) or last-" + str(w) + " steps | exact | re-encode the prefix |",
             "|---|---|---|---|---|---|"]
    ms = lambda d: " / ".join(f"{d[t] if t in d else d[str(t)]:.2f}" for t in ts)  # noqa: E731 (JSON keys are str)
    for name, r in costs["encoders"].items():
        tps = [c["timesteps_per_second"] for c in cells if c["arch"] == r["arch"] and c.get("timesteps_per_second")]
        fast = ("incremental " + ms(r["incremental_ms"])) if "incremental_ms" in r else f"window {ms(r['window_ms'])}"
        lines.append(f"| {name} | {r['parameters']:,} | {np.mean(tps):,.0f} |" if tps else f"| {name} | "
                     f"{r['parameters']:,} | - |")
        lines[-1] += f" {fast} | {ms(r['exact_ms'])} | {ms(r['reencode_ms'])} |"
    return "\n".join(lines) + "\n"


def plot_curves(out: Path, cells: list[dict]) -> None:
    """Validation figures against steps for every cell (curves.png): convergence, not a snapshot."""
    plt = pyplot()
    panels = [("recall@9", "within-group Recall@9"), ("infonce", "test InfoNCE"),
              ("cross_source/min", "cross-source top-1 (lowest setting)")]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4), dpi=110)
    for c in cells:
        rows = [json.loads(x) for x in (out / c["cell"] / "metrics.jsonl").read_text().splitlines() if '"val"' in x]
        for ax, (k, title) in zip(axes, panels):
            pts = [(r["step"], r[k]) for r in rows if k in r]
            if pts:
                ax.plot(*zip(*pts), "-", lw=1.2, label=c["cell"])
    for ax, (_, title) in zip(axes, panels):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("optimiser step")
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=6, loc="lower right")
    save_figure(fig, out / "curves.png")


def markdown_table(cells: list[dict]) -> str:
    xs = any("cross_source/min" in c for c in cells)
    lines = ["| features | arch | seed | steps (best) | test InfoNCE | R@1 | R@5 | R@9 | MAP@R |"
             + (" cross-source min |" if xs else "") + " train s |",
             "|---|---|---|---|---|---|---|---|---|" + ("---|" if xs else "") + "---|"]
    for c in cells:
        f = lambda k: "-" if c.get(k) is None else f"{c[k]:.4f}"  # noqa: E731
        stop = "" if c.get("best_step") is None else f" ({c['best_step']})"
        lines.append(f"| {c['features']} | {c['arch']} | {c['seed']} | {c['steps']}{stop} | {f('infonce')} | "
                     f"{f('recall@1')} | {f('recall@5')} | {f('recall@9')} | {f('map@r')} |"
                     + (f" {f('cross_source/min')} |" if xs else "") + f" {c['train_seconds']:.0f} |")
    return "\n".join(lines) + "\n"


def plot_ablation(cells: list[dict], out: Path) -> None:
    """arch_loss.png (Fig. 3: test InfoNCE by architecture) and feature_recall.png (Fig. 5:
    Recall@K by feature set, for the Bi-GRU); the mean over a cell's seeds, bars at +- sd."""
    import numpy as np

    plt = pyplot()
    feats = [f for f in FEATURE_ORDER if any(c["features"] == f for c in cells)]
    archs = [a for a in ARCHS if any(c["arch"] == a for c in cells)]

    rows = {(r["features"], r["arch"]): r for r in summarise(cells)}

    def stat(fs, arch, k):  # mean and sd over the cell's seeds
        v = rows.get((fs, arch), {}).get(k)
        return (np.nan, 0.0) if v is None else (v["mean"], v["sd"] or 0.0)

    fig, ax = plt.subplots(figsize=(6.5, 3.8), dpi=120)
    w = 0.8 / max(1, len(feats))
    for i, fs in enumerate(feats):
        m, sd = zip(*[stat(fs, a, "infonce") for a in archs])
        ax.bar(np.arange(len(archs)) + i * w, m, w, yerr=sd, capsize=2, label=fs)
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
        m, sd = zip(*[stat(fs, arch, k) for fs in feats])
        ax.bar(np.arange(len(feats)) + i * w, m, w, yerr=sd, capsize=2, label=k)
    ax.set_xticks(np.arange(len(feats)) + w)
    ax.set_xticklabels(feats)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("Recall@K (normalised)")
    ax.set_title(f"Retrieval by feature set ({arch})")
    ax.legend(fontsize=7, loc="upper left")
    save_figure(fig, out / "feature_recall.png")
