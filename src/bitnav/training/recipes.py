"""The training-recipe grid: batch composition x group composition, at equal steps.

Cells: random or hard-negative batches (``hard_negative_ratio``), on groups of augmented
variants only or on groups that also hold real follower executions of their path
(``bitnav data build --executions``). Every cell trains the same encoder from the same
seed for the same number of steps, then is scored on the same within-group validation
groups (Recall@K, MAP@R) and on the cross-source benchmark (follower executions of the
validation paths against their official actions). Outputs: one run folder per cell,
``recipes.json``, ``recipes.md`` and ``recipes.png``.
"""

from __future__ import annotations

import copy
import json
import logging
import time
from pathlib import Path

import numpy as np

from ..data.groups import read_groups
from ..errors import InputError
from ..evaluation.cross_source import DEFAULT_POLICIES, cross_source_benchmark, real_executions
from ..evaluation.encoder_eval import end_pose_baseline, evaluate_encoder
from ..io import write_json, write_text
from ..models.encoder import TrajectoryEncoder
from ..plotting import pyplot, save_figure
from .config import TrainConfig
from .loop import train

log = logging.getLogger(__name__)


def recipe_cells(aug_data: str, exec_data: str, hard_ratio: float = 0.5) -> dict[str, dict]:
    """The four cells of the grid, name -> TrainConfig overrides."""
    return {
        "random/augmented": {"data": aug_data, "hard_negative_ratio": 0.0},
        f"hard{hard_ratio:g}/augmented": {"data": aug_data, "hard_negative_ratio": hard_ratio},
        "random/+executions": {"data": exec_data, "hard_negative_ratio": 0.0},
        f"hard{hard_ratio:g}/+executions": {"data": exec_data, "hard_negative_ratio": hard_ratio},
    }


def run_recipe_ablation(base: TrainConfig, arch: str, aug_data: str, exec_data: str | None, hard_ratio: float,
                        out: str | Path, vlnce: str | None = None) -> dict:
    """The recipe grid as ``bitnav ablate --grid recipe`` runs it: one architecture, every
    cell validated on all validation groups and on the cross-source benchmark of val_unseen."""
    from dataclasses import replace

    if not exec_data:
        raise InputError("the recipe grid needs groups with real executions (`bitnav data build --executions`)")
    if not 0 < hard_ratio <= 1:
        raise InputError(f"the hard-negative ratio must lie in (0, 1], got {hard_ratio}")
    base = copy.deepcopy(base)
    base.encoder, base.val_max_groups = replace(base.encoder, arch=arch), None
    execs = real_executions(vlnce, "val_unseen", DEFAULT_POLICIES)
    return run_recipe_grid(base, recipe_cells(aug_data, exec_data, hard_ratio), out, execs)


def run_recipe_grid(base: TrainConfig, cells: dict[str, dict], out: str | Path, executions: dict,
                    outputs=("z", "pooled")) -> dict:
    """Train every cell (finished ones are read back, interrupted ones resumed) and score it.

    Args:
        base: the shared configuration (encoder, steps, schedule, seed, ``val``).
        cells: name -> overrides of ``base`` (:func:`recipe_cells`).
        executions: :func:`~bitnav.evaluation.cross_source.real_executions` of the validation split.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    val = read_groups(base.val)
    rows = []
    for name, overrides in cells.items():
        run_dir = out / name.replace("/", "_").replace("+", "")
        cfg = copy.deepcopy(base)
        for k, v in overrides.items():
            setattr(cfg, k, v)
        cfg.out = str(run_dir)
        t0 = time.perf_counter()
        done = run_dir / "results.json"
        if done.exists() and json.loads(done.read_text()).get("global_step") == base.max_steps:
            summary = json.loads(done.read_text())
        else:
            partial = (run_dir / "checkpoints" / "latest.json").exists()
            summary = train(cfg, resume=partial, force=not partial)
        model = TrajectoryEncoder.from_pretrained(run_dir)
        within = evaluate_encoder(model, val)
        cross = cross_source_benchmark({"encoder": model}, executions, outputs)
        row = {"cell": name, "data": cfg.data, "hard_negative_ratio": cfg.hard_negative_ratio,
               "steps": summary["global_step"], "train_seconds": summary["train_seconds"],
               "wall_seconds": round(time.perf_counter() - t0, 1),
               "within": {k: within[k] for k in ("recall@1", "recall@9", "map@r", "infonce")},
               "cross_source": {p: {k: {m: v[m] for m in ("top1", "top5", "mean_rank", "map")}
                                    for k, v in r.items() if k != "execution"}
                                for p, r in cross["policies"].items()}}
        rows.append(row)
        log.info("recipe %s: R@9 %.4f, cross-source z top-1 %s", name, within["recall@9"],
                 {p: round(r["encoder/z"]["top1"], 4) for p, r in row["cross_source"].items()})
    base_within = end_pose_baseline(val)
    result = {"config": base.to_dict(), "cells": rows,
              "end_pose_within": {k: base_within[k] for k in ("recall@1", "recall@9", "map@r")}}
    write_json(out / "recipes.json", result)
    write_text(out / "recipes.md", recipes_table(result))
    plot_recipes(result, out / "recipes.png")
    return result


def recipes_table(result: dict, output: str = "z") -> str:
    """Markdown: within-group R@9 / MAP@R and cross-source top-1 per policy, a row per cell."""
    policies = list(result["cells"][0]["cross_source"]) if result["cells"] else []
    head = ["cell", "R@9", "MAP@R"] + [f"{p} top-1" for p in policies] + ["train s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in result["cells"]:
        vals = [c["cell"], f"{c['within']['recall@9']:.4f}", f"{c['within']['map@r']:.4f}"]
        vals += [f"{c['cross_source'][p][f'encoder/{output}']['top1']:.4f}" for p in policies]
        lines.append("| " + " | ".join(vals + [f"{c['train_seconds']:.0f}"]) + " |")
    if result["cells"]:
        c0 = result["cells"][0]["cross_source"]
        e = result["end_pose_within"]
        vals = ["end-pose baseline", f"{e['recall@9']:.4f}", f"{e['map@r']:.4f}"]
        vals += [f"{c0[p]['end_pose']['top1']:.4f}" for p in policies]
        lines.append("| " + " | ".join(vals + ["-"]) + " |")
    return "\n".join(lines) + "\n"


def plot_recipes(result: dict, path: Path, output: str = "z") -> None:
    """Cross-source top-1 by policy, a bar per cell, the end-pose baseline as a marker."""
    plt = pyplot()
    cells = result["cells"]
    if not cells:
        return
    policies = list(cells[0]["cross_source"])
    fig, ax = plt.subplots(figsize=(7.5, 3.8), dpi=120)
    w = 0.8 / (len(cells) + 1)
    x = np.arange(len(policies))
    for i, c in enumerate(cells):
        ax.bar(x + i * w, [c["cross_source"][p][f"encoder/{output}"]["top1"] for p in policies], w,
               label=f"{c['cell']} (R@9 {c['within']['recall@9']:.3f})")
    ax.bar(x + len(cells) * w, [cells[0]["cross_source"][p]["end_pose"]["top1"] for p in policies], w,
           color="gray", label="end-pose nearest neighbour")
    ax.set_xticks(x + w * len(cells) / 2)
    ax.set_xticklabels(policies, fontsize=7)
    lo = min(min(c["cross_source"][p][f"encoder/{output}"]["top1"] for c in cells for p in policies), 0.9)
    ax.set_ylim(max(0.0, lo - 0.05), 1.0)
    ax.set_ylabel(f"cross-source top-1 ({output})")
    ax.set_title(f"Recipes at {cells[0]['steps']} steps: follower execution -> official actions (val_unseen)",
                 fontsize=9)
    ax.legend(fontsize=6, loc="lower left")
    save_figure(fig, path)
