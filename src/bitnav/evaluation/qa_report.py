"""Table I and Fig. 7 from a QA result: a Markdown table and two figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..plotting import pyplot, save_figure
from ..queries import PATH_SHAPE_QUERIES
from .qa import BINS, bin_label

SETUP_NAMES = {"bite": "BITE", "summary": "Summary", "no_history": "w/o Hist.", "text_history": "w/ Hist."}
SETUP_ORDER = ("bite", "summary", "no_history", "text_history")


def table_markdown(accuracy: dict, queries, bins=BINS) -> str:
    """Table I's layout: a row per query, a column per (bin, setup), then overall."""
    setups = [s for s in SETUP_ORDER if s in accuracy]
    bins = [bin_label(lo, hi) for lo, hi in bins]
    head = "| Steps | " + " | ".join(f"{b} {SETUP_NAMES[s]}" for b in bins for s in setups) + " | overall " + \
           " | overall ".join(SETUP_NAMES[s] for s in setups) + " |"
    sep = "|" + "---|" * (1 + len(bins) * len(setups) + len(setups))
    rows = [head, sep]
    means = {(b, s): [] for b in bins + ["overall"] for s in setups}
    for q in queries:
        cells = []
        for b in bins + ["overall"]:
            for s in setups:
                v = accuracy[s][q].get(b)
                cells.append("-" if v is None else f"{v:.2f}")
                if v is not None:
                    means[(b, s)].append(v)
        rows.append(f"| {q} | " + " | ".join(cells) + " |")
    rows.append("| Mean | " + " | ".join(
        f"{np.mean(means[(b, s)]):.2f}" if means[(b, s)] else "-" for b in bins + ["overall"] for s in setups) + " |")
    return "\n".join(rows) + "\n"


def classes_markdown(accuracy: dict, queries) -> str:
    """Per-answer accuracy (with counts) and balanced accuracy of every query and setup."""
    setups = [s for s in SETUP_ORDER if s in accuracy]
    rows = ["| query | answer | n | " + " | ".join(SETUP_NAMES[s] for s in setups) + " |",
            "|---|---|---|" + "---|" * len(setups)]
    for q in queries:
        first = accuracy[setups[0]][q]
        for c, v in first.get("per_class", {}).items():
            cells = [f"{accuracy[s][q]['per_class'].get(c, {}).get('accuracy', float('nan')):.2f}" for s in setups]
            rows.append(f"| {q} | {c} | {v['n']} | " + " | ".join(cells) + " |")
        rows.append(f"| {q} | **balanced** | | " + " | ".join(
            f"**{accuracy[s][q].get('balanced', float('nan')):.2f}**" for s in setups) + " |")
    return "\n".join(rows) + "\n"


def query_means(accuracy: dict) -> dict:
    """Per setup: the mean accuracy and mean balanced accuracy over all its queries and over
    the path-shape queries it asked (``{setup: {"all": {...}, "path_shape": {...}}}``)."""
    out = {}
    for s in [s for s in SETUP_ORDER if s in accuracy]:
        acc = accuracy[s]
        groups = {"all": list(acc), "path_shape": [q for q in acc if q in PATH_SHAPE_QUERIES]}
        out[s] = {g: {"queries": len(qs),
                      "accuracy": float(np.mean([acc[q]["overall"] for q in qs])),
                      "balanced": float(np.mean([acc[q].get("balanced", np.nan) for q in qs]))}
                  for g, qs in groups.items() if qs}
    return out


def means_markdown(accuracy: dict) -> str:
    """Overall accuracy (balanced in brackets) of every query and setup, then the means of
    :func:`query_means`: the table that puts the setups side by side in a few lines."""
    setups = [s for s in SETUP_ORDER if s in accuracy]
    queries = list(accuracy[setups[0]])
    rows = ["| query | " + " | ".join(f"{SETUP_NAMES[s]} (balanced)" for s in setups) + " |",
            "|---|" + "---|" * len(setups)]
    for q in queries:
        rows.append(f"| {q} | " + " | ".join(
            f"{accuracy[s][q]['overall']:.3f} ({accuracy[s][q].get('balanced', float('nan')):.3f})"
            for s in setups) + " |")
    means = query_means(accuracy)
    for g, label in (("all", "all"), ("path_shape", "path-shape")):
        if all(g in means[s] for s in setups):
            n = means[setups[0]][g]["queries"]
            rows.append(f"| **mean, {label} ({n})** | " + " | ".join(
                f"**{means[s][g]['accuracy']:.3f}** ({means[s][g]['balanced']:.3f})" for s in setups) + " |")
    return "\n".join(rows) + "\n"


def plot_tokens(tokens: dict, steps, out: Path, title: str) -> None:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
    for s, counts in tokens.items():
        ax.plot(steps, counts, label=f"{SETUP_NAMES.get(s, s)} ({counts[-1]} at step {steps[-1]})")
    ax.set_xlabel("step")
    ax.set_ylabel("input tokens per query")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, out)


def plot_accuracy(per_item: dict, lengths, query: str, out: Path, frac: float = 0.2) -> None:
    """Accuracy against trajectory length, LOWESS-smoothed (statsmodels, frac 0.2)."""
    plt = pyplot()
    from statsmodels.nonparametric.smoothers_lowess import lowess

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
    x = np.asarray(lengths, dtype=float)
    for s, items in per_item.items():
        if query not in items:
            continue
        y = np.asarray(items[query], dtype=float)
        xs = x[np.asarray(items["index"])] if "index" in items else x
        sm = lowess(y, xs, frac=frac, it=0, return_sorted=True)  # it=0: robust re-weighting would drop the misses
        # a local linear fit of 0/1 outcomes can leave [0, 1] at the ends; accuracy cannot
        ax.plot(sm[:, 0], np.clip(sm[:, 1], 0.0, 1.0), label=f"{SETUP_NAMES.get(s, s)} ({y.mean():.2f})")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("steps")
    ax.set_ylabel("accuracy (LOWESS, frac 0.2)")
    ax.set_title(f"{query}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, out)


def write_report(result: dict, folder: Path) -> str:
    """Table I (``qa_table.md``) and the Fig. 7 figures beside a QA result; returns the table."""
    folder = Path(folder)
    from ..io import write_text

    queries = list(next(iter(result["accuracy"].values())))
    bins = [tuple(b) for b in result.get("bins", BINS)]
    table = table_markdown(result["accuracy"], queries, bins)
    write_text(folder / "qa_table.md", table)
    write_text(folder / "qa_classes.md", classes_markdown(result["accuracy"], queries))
    write_text(folder / "qa_means.md", means_markdown(result["accuracy"]))
    tokens = result["tokens"]
    plot_tokens(tokens["qwen3"], tokens["steps"], folder / "qa_tokens.png", "prompt tokens (Qwen3 tokenizer)")
    for q in queries:
        plot_accuracy(result["per_item"], result["lengths"], q, folder / f"qa_accuracy_{q}.png")
    return table


_PER_SETUP = ("precision", "answered", "accuracy", "per_item")


def merge_qa_results(results, replace: bool = False) -> dict:
    """One QA result from several runs of the same protocol that asked different setups (for
    example text history run on its own): their setups side by side.

    The runs must have asked the same trajectories (source and lengths), the same queries and
    the same language model. A setup that appears in more than one run raises, unless
    ``replace``: then the first run's rows are kept and the later ones dropped, so a new run
    listed first updates an older merged table. ``merged_from`` keeps the config of every run
    whose rows are in the result (a merged input contributes its own ``merged_from``), each
    with the setups it gave. Raises :class:`InputError` otherwise.
    """
    results = list(results)
    if not results:
        raise InputError("nothing to merge")
    first = results[0]
    out = {k: v for k, v in first.items() if k not in _PER_SETUP + ("config", "projectors", "table", "merged_from")}
    out.update({k: {} for k in _PER_SETUP}, projectors={}, merged_from=[])
    queries = list(next(iter(first["accuracy"].values())))
    for i, r in enumerate(results):
        for key in ("source", "lengths", "lm", "bins", "max_new_tokens"):
            if r.get(key) != first.get(key):
                raise InputError(f"result {i + 1} differs from the first in {key!r}: they did not ask the same questions")
        kept = []
        for setup, acc in r["accuracy"].items():
            if setup in out["accuracy"]:
                if replace:
                    continue
                raise InputError(f"setup {setup!r} is in more than one result")
            if list(acc) != queries:
                raise InputError(f"result {i + 1} asked other queries ({', '.join(acc)}) than the first ({', '.join(queries)})")
            for k in _PER_SETUP:
                out[k][setup] = r[k][setup]
            if setup in r.get("projectors", {}):
                out["projectors"][setup] = r["projectors"][setup]
            kept.append(setup)
        for cfg in r.get("merged_from") or [r.get("config", {})]:
            gave = [s for s in cfg.get("setups", kept) if s in kept]
            if gave:
                out["merged_from"].append(dict(cfg, setups=gave))
    return out
