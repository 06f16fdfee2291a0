"""The run report: one self-contained HTML page, and the same in Markdown, from a run folder.

:func:`write_report` reads the results a run folder holds (``bitnav demo`` writes all of
them; any earlier run folder works) and writes ``report.html`` (figures embedded as
``data:`` URIs, inline CSS, no script and nothing fetched from outside the file) and
``report.md`` beside it (figures under ``figures/``, referenced by relative name). Every
section appears only when its inputs exist and says what is missing otherwise, and states
which data, checkpoint and command produced it and how long that took.

Results are recognised by their content, not their file names, in the folder and one
level below it:

- ``steps.json`` (format ``bitnav-demo-steps/1``, below): the demo's record of its steps;
- a follower check (``bitnav data check-follower --json``): ``median_length_ratio``;
- group files (``*.parquet`` of ``bitnav data build``) and ``group_executions.json``
  (format ``bitnav-group-executions/1``: ``group``, ``source_id``, ``split``, ``gt`` (the
  path's official actions) and ``executions`` (follower setting -> actions));
- within-group retrieval (``bitnav eval retrieval --json``): ``end_pose_baseline``;
- the cross-source benchmark (``bitnav eval cross-source --json``): ``policies``, ``paths``;
- trajectory QA (``bitnav eval qa --json``): ``accuracy``, ``per_item``, ``tokens``;
- streaming latency: ``bitnav bench --json`` (key ``streaming``) or the demo's sweep
  (format ``bitnav-streaming-sweep/1``: ``steps`` and ``series`` (label -> ms per step));
- the ablation grids' ``arch_loss.png``, ``feature_recall.png`` and ``recipes.png`` with
  their ``ablation.json`` / ``recipes.json``, in the folder or else in the repository's
  ``docs/ablation/``.

``steps.json``::

    {"format": "bitnav-demo-steps/1", "bitnav_version": "0.1.0", "command": "bitnav demo ...",
     "started": "2026-12-14T05:00:00", "finished": "...", "total_seconds": 312.4,
     "quick": false, "threads": 2, "environment": {"python": ..., "torch": ..., "cpus": 2, ...},
     "data": {"kind": "vlnce" | "procedural", "root": "../shared/data/r2r_vlnce_v1-3" | null,
              "note": "one line"},
     "steps": [{"name": "follower", "title": "Follower check", "status": "ok" | "skipped" | "failed",
                "command": "bitnav data check-follower --vlnce ... --split val_unseen --json",
                "inputs": {"data": ..., "checkpoint": ...}, "outputs": ["follower.json"],
                "seconds": 3.1, "note": "one line or null"}, ...]}

``outputs`` are paths relative to the run folder; a section finds its step by them.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._version import __version__
from ..data.follower import TRAIN_EXECUTIONS, FollowerConfig
from ..data.groups import load_manifest, read_groups
from ..errors import InputError
from ..features.motion import integrate_actions
from ..io import write_text
from ..plotting import pyplot, save_figure
from .qa import BINS
from .qa_report import SETUP_NAMES, classes_markdown, plot_accuracy, plot_tokens, table_markdown

log = logging.getLogger(__name__)
STEPS_FORMAT = "bitnav-demo-steps/1"
EXECUTIONS_FORMAT = "bitnav-group-executions/1"
STREAMING_FORMAT = "bitnav-streaming-sweep/1"
FIGURES = "figures"
ABLATION_FIGURES = (("arch_loss.png", "feature_recall.png"), ("recipes.png",))  # the two grids
RETRIEVAL_ROWS = ("recall@1", "recall@5", "recall@9", "map@r", "precision@1", "hit@5", "recall@9_paper")
# The bench's keys, in words (the demo's sweep names its series itself).
STREAMING_LABELS = {"exact_bigru_ms": "exact Bi-GRU memory", "reencode_nn_gru_ms": "re-encode prefix (nn.GRU)",
                    "incremental_gru_ms": "incremental GRU memory", "incremental_nn_gru_ms": "nn.GRU, one call a step"}
# No src/href other than data: URIs and in-page anchors, no url(...) and no @import.
_EXTERNAL = re.compile(r"""(?:\b(?:src|href|srcset|poster|action)\s*=\s*["']?(?!data:|#)[^\s"'>]+)"""
                       r"""|url\(\s*["']?(?!data:)|@import""", re.I)


# ---------------------------------------------------------------- the page's parts
@dataclass
class Section:
    """One part of the report: a title and blocks in order (text, facts, tables, figures, notes)."""

    key: str
    title: str
    blocks: list = field(default_factory=list)

    def text(self, s: str) -> None:
        self.blocks.append(("text", s))

    def facts(self, rows: list[tuple[str, str]]) -> None:
        self.blocks.append(("facts", rows))

    def table(self, markdown: str, caption: str = "", grouped: bool = False) -> None:
        """A Markdown table; ``grouped``: header cells "GROUP NAME" share a top header row."""
        self.blocks.append(("table", markdown, caption, grouped))

    def figures(self, figs: list[tuple[Path, str]]) -> None:
        """A row of figures: (PNG path, caption) each."""
        self.blocks.append(("figures", figs))

    def missing(self, s: str) -> None:
        self.blocks.append(("missing", s))

    def details(self, summary: str, markdown: str) -> None:
        self.blocks.append(("details", summary, markdown))

    @property
    def empty(self) -> bool:
        return all(b[0] == "missing" for b in self.blocks)


@dataclass
class Context:
    """What every section needs: the folders, the results found and the demo's steps."""

    run_dir: Path
    fig_dir: Path
    results: dict
    steps: dict | None
    repo: Path | None

    def step_for(self, path: Path | str) -> dict | None:
        """The steps.json entry whose outputs include ``path`` (relative to the run folder)."""
        if not self.steps:
            return None
        rel = _rel(self.run_dir, Path(path))
        for s in self.steps.get("steps", []):
            if rel in s.get("outputs", []):
                return s
        return None

    def step_named(self, name: str) -> dict | None:
        return next((s for s in (self.steps or {}).get("steps", []) if s.get("name") == name), None)

    def figure(self, name: str) -> Path:
        self.fig_dir.mkdir(parents=True, exist_ok=True)
        return self.fig_dir / name


def _rel(base: Path, path: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path)


def _seconds(s) -> str:
    if s is None:
        return "not recorded"
    s = float(s)
    return f"{s:.1f} s" if s < 120 else f"{s:.0f} s ({s / 60:.1f} min)"


def provenance(ctx: Context, path: Path | None, data: str | None, checkpoint: str | None,
               command: str | None, seconds: float | None = None, step: str | None = None) -> list[tuple[str, str]]:
    """The facts line of a section: data, checkpoint, command and time. The steps.json entry
    named ``step``, else the one that wrote ``path``, gives the command and time; without
    one the equivalent command is shown."""
    step = (ctx.step_named(step) if step else None) or (ctx.step_for(path) if path is not None else None)
    rows = []
    if data:
        rows.append(("Data", data))
    if checkpoint:
        rows.append(("Checkpoint", checkpoint))
    if step and step.get("command"):
        rows.append(("Command", step["command"]))
    elif command:
        rows.append(("Command (equivalent)", command))
    took = step.get("seconds") if step else seconds
    rows.append(("Took", _seconds(took) + ("" if step or seconds is not None else " (no steps.json entry)")))
    if path is not None:
        rows.append(("From", _rel(ctx.run_dir, path)))
    return rows


# ---------------------------------------------------------------- finding results
def classify(obj) -> str | None:
    """Which kind of result a parsed JSON file is (None: not one the report reads)."""
    if not isinstance(obj, dict):
        return None
    fmt = obj.get("format")
    if fmt == STEPS_FORMAT:
        return "steps"
    if fmt == EXECUTIONS_FORMAT:
        return "executions"
    if fmt == STREAMING_FORMAT or isinstance(obj.get("streaming"), dict):
        return "streaming"
    if "median_length_ratio" in obj and "normalized_edit_distance" in obj:
        return "follower"
    if "end_pose_baseline" in obj and "recall@1" in obj:
        return "retrieval"
    if isinstance(obj.get("policies"), dict) and "paths" in obj:
        return "cross_source"
    if {"accuracy", "per_item", "tokens"} <= set(obj):
        return "qa"
    if isinstance(obj.get("cells"), list) and "config" in obj:
        return "grid"
    return None


def find_results(run_dir: Path) -> dict[str, list[tuple[Path, dict]]]:
    """Results in ``run_dir`` and its subfolders one level down, by kind, in path order."""
    found: dict[str, list] = {k: [] for k in ("steps", "executions", "streaming", "follower", "retrieval",
                                              "cross_source", "qa", "grid")}
    paths = sorted(run_dir.glob("*.json")) + sorted(p for p in run_dir.glob("*/*.json")
                                                    if p.parent.name != FIGURES)
    for path in paths:
        if path.name.endswith(".manifest.json"):
            continue  # read with its group file
        try:
            obj = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            log.warning("%s: skipped, not readable JSON (%s)", path, e)
            continue
        kind = classify(obj)
        if kind:
            found[kind].append((path, obj))
    # the paper's protocol first, then the real paths, then any other
    found["qa"].sort(key=lambda po: {"random": 0, "r2r": 1}.get(str(po[1].get("protocol", "random")), 2))
    found["groups"] = sorted(run_dir.glob("*.parquet")) + sorted(run_dir.glob("*/*.parquet"))
    return found


def repo_root() -> Path | None:
    """The checkout bitnav runs from (for docs/ablation), else the working folder if it has docs/."""
    here = Path(__file__).resolve().parents[3]
    for root in (here, Path.cwd()):
        if (root / "docs").is_dir() and (root / "pyproject.toml").is_file():
            return root
    return None


# ---------------------------------------------------------------- figures drawn here
def _path_xy(actions) -> np.ndarray:
    """Dead-reckoned positions (T+1, 2) from the start, start heading along +x."""
    return np.vstack([[0.0, 0.0], integrate_actions(np.asarray(actions)).c])


def plot_group_and_executions(table, group: int, executions: dict | None, out: Path) -> dict:
    """Left: the group's variants on the plane; right: real executions of the same path
    (the official actions and each follower setting), on the same axes."""
    plt = pyplot()
    idx = np.flatnonzero(table.group_id == group)
    if idx.size == 0:
        raise InputError(f"group {group} is not in the group file")
    panels = 2 if executions else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.4 * panels, 5.2), dpi=110, squeeze=False)
    cmap = plt.get_cmap("tab10")
    ends = []
    left = axes[0, 0]
    for n, i in enumerate(idx):
        xy = _path_xy(table.actions[i])
        v = int(table.variant[i])
        label = f"v{v}: source, {len(table.actions[i])} steps" if v == 0 else f"v{v}: {len(table.actions[i])} steps"
        # the source as a wide grey band underneath, so that variants on top of it stay visible
        left.plot(xy[:, 0], xy[:, 1], color="0.6" if v == 0 else cmap(n % 10), lw=5 if v == 0 else 1.3,
                  alpha=0.7 if v == 0 else 0.9, label=label, zorder=1 if v == 0 else 2, solid_capstyle="round")
        ends.append(xy[-1])
    src = table.source_id[idx[0]] if table.source_id else ""
    left.set_title(f"group {group}: {idx.size} variants (augmented)", fontsize=11)
    drawn = [ax for ax in axes[0]]
    if executions:
        right = axes[0, 1]
        xy = _path_xy(executions["gt"])
        right.plot(xy[:, 0], xy[:, 1], color="0.6", lw=5, alpha=0.7, solid_capstyle="round", zorder=1,
                   label=f"official actions, {len(executions['gt'])} steps")
        for n, (policy, acts) in enumerate(executions["executions"].items()):
            xy = _path_xy(acts)
            right.plot(xy[:, 0], xy[:, 1], color=cmap(n % 10), lw=1.4, alpha=0.9, zorder=2,
                       ls=("-", "--", "-.", ":")[n % 4], label=f"follower {policy}, {len(acts)} steps")
        right.set_title(f"real executions of the same path ({len(executions['executions'])} followers)", fontsize=11)
    for ax in drawn:
        ax.scatter([0], [0], marker="o", s=70, color="black", zorder=5)
        ax.annotate("", xy=(0.6, 0), xytext=(0, 0), arrowprops=dict(arrowstyle="->", lw=1.5))
        ax.grid(alpha=0.3)
        ax.set_xlabel("x (m), start heading along +x")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=7.5, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)  # off the paths
    if panels == 2:  # the same scale on both sides, so that the spread is comparable
        lims = [ax.get_xlim() + ax.get_ylim() for ax in drawn]
        lo_x, hi_x = min(v[0] for v in lims), max(v[1] for v in lims)
        lo_y, hi_y = min(v[2] for v in lims), max(v[3] for v in lims)
        for ax in drawn:
            ax.set_xlim(lo_x, hi_x)
            ax.set_ylim(lo_y, hi_y)
            ax.set_aspect("equal", adjustable="box")
    else:
        drawn[0].set_aspect("equal", adjustable="datalim")
    fig.suptitle(f"path {src}", fontsize=12)
    save_figure(fig, out)
    spread = float(np.max(np.linalg.norm(np.asarray(ends) - np.mean(ends, axis=0), axis=1)))
    return {"variants": int(idx.size), "source_id": src, "end_spread_m": spread}


def plot_cross_source_bars(result: dict, out: Path, metric: str = "top1") -> None:
    """Cross-source top-1 by follower setting: one bar per method in each policy's group."""
    plt = pyplot()
    policies = list(result["policies"])
    methods = [k for k in result["policies"][policies[0]] if k != "execution"]
    fig, ax = plt.subplots(figsize=(max(7.0, 1.1 * len(policies) + 3.2), 3.6), dpi=110)
    width = 0.8 / len(methods)
    cmap = plt.get_cmap("tab10")
    for j, m in enumerate(methods):
        vals = [result["policies"][p].get(m, {}).get(metric, np.nan) for p in policies]
        ax.bar(np.arange(len(policies)) + (j - (len(methods) - 1) / 2) * width, vals, width,
               label=m.replace("/z", " (z)"), color=cmap(j % 10))
    held = _held_out(policies)
    ax.set_xticks(np.arange(len(policies)))
    ax.set_xticklabels([p + (" *" if p in held else "") for p in policies], fontsize=9)
    ax.set_ylim(0, 1.0)
    ax.set_ylabel(metric.replace("top1", "top-1"))
    ax.set_xlabel("follower setting of the query" + ("   (* in no training group)" if held else ""))
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)  # beside, not on, the bars
    ax.set_title(f"cross-source retrieval over {result['paths']} paths", fontsize=11)
    save_figure(fig, out)


def _held_out(policies) -> set:
    """Follower settings whose executions join no training group (the default follower
    builds the train sources, so it is not held out)."""
    return {p for p in policies if p not in TRAIN_EXECUTIONS and p != FollowerConfig().policy}


def streaming_series(obj: dict) -> tuple[list[int], dict[str, list[float]], dict]:
    """(steps, {label: ms per step}, facts) from the demo's sweep or a bench JSON."""
    if obj.get("format") == STREAMING_FORMAT:
        return list(obj["steps"]), dict(obj["series"]), obj
    s = obj["streaming"]
    keys = [k for k in s if k.endswith("_ms") and isinstance(s[k], dict)]
    steps = sorted({int(t) for k in keys for t in s[k]})
    series = {STREAMING_LABELS.get(k, k): [s[k].get(str(t), s[k].get(t, np.nan)) for t in steps] for k in keys}
    return steps, series, {"threads": s.get("threads"), "environment": obj.get("environment", {}),
                           "quick": obj.get("quick")}


def plot_streaming(steps, series: dict, out: Path, title: str) -> None:
    """Milliseconds per memory step against the step, log-log."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for label, ms in series.items():
        ax.plot(steps, ms, "o-", ms=3.5, lw=1.4, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import FuncFormatter

    plain = FuncFormatter(lambda v, _: f"{v:g}")  # 0.1, 1, 10 ms read better than powers of ten
    ax.xaxis.set_major_formatter(plain)
    ax.yaxis.set_major_formatter(plain)
    ax.set_xlabel("step t (trajectory length so far)")
    ax.set_ylabel("ms per step (step + read-out)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=11)
    save_figure(fig, out)


# ---------------------------------------------------------------- sections
def section_overview(ctx: Context) -> Section:
    sec = Section("overview", "Run")
    st = ctx.steps
    rows = [("Run folder", str(ctx.run_dir)), ("Report written", time.strftime("%Y-%m-%d %H:%M")),
            ("bitnav", __version__)]
    if st:
        d = st.get("data", {})
        rows += [("Data", f"{d.get('kind', '?')}: {d.get('root') or 'procedural generator'}"),
                 ("Command", st.get("command", "bitnav demo")), ("Started", st.get("started", "?")),
                 ("Wall time", _seconds(st.get("total_seconds"))),
                 ("Threads", str(st.get("threads"))),
                 ("Sizes", "quick (tiny, for tests)" if st.get("quick") else "full")]
        env = st.get("environment", {})
        if env:
            rows.append(("Machine", ", ".join(f"{k} {v}" for k, v in env.items())))
        sec.facts(rows)
        if d.get("kind") == "procedural" and d.get("note"):
            sec.missing(d["note"])
        lines = ["| step | status | seconds | command |", "|---|---|---|---|"]
        for s in st.get("steps", []):
            note = f" ({s['note']})" if s.get("note") else ""
            cmd = (s.get("command") or "").replace("|", "\\|")
            lines.append(f"| {s.get('title', s['name'])} | {s.get('status', '?')}{note} | "
                         f"{s.get('seconds', 0):.1f} | `{cmd}` |")
        sec.table("\n".join(lines) + "\n", "Steps of the run, in order (steps.json)")
    else:
        sec.facts(rows)
        sec.missing("No steps.json here: the commands below are the equivalent ones, and times were not recorded.")
    return sec


def section_groups(ctx: Context) -> Section:
    sec = Section("groups", "Groups on the plane and real executions")
    res = ctx.results
    if res["follower"]:
        path, f = res["follower"][0]
        sec.facts(provenance(ctx, path, f"{f.get('split', '?')}: {f.get('paths')} paths with official actions",
                             None, f"bitnav data check-follower --split {f.get('split', 'val_unseen')} --json"))
        keys = ("median_length_ratio", "median_end_diff_m", "p90_end_diff_m", "normalized_edit_distance",
                "turns_ratio", "forward_ratio")
        sec.table("| follower against official actions | value |\n|---|---|\n" +
                  "".join(f"| {k} | {f[k]:.3f} |\n" for k in keys if k in f),
                  f"Waypoint follower ({f.get('follower', {}).get('policy', '?')}) against the official actions")
    else:
        sec.missing("No follower check (the JSON of `bitnav data check-follower --json`; needs VLN-CE data with gt).")
    if not res["groups"]:
        sec.missing("No group file (`bitnav data build ... --out FILE.parquet`): no group to draw.")
        return sec
    gpath = res["groups"][0]
    execs = res["executions"][0][1] if res["executions"] else None
    group = int(execs["group"]) if execs else 0
    table = read_groups(gpath)
    out = ctx.figure("group.png")
    info = plot_group_and_executions(table, group, execs, out)
    man = load_manifest(gpath) or {}
    n_groups = len(np.unique(table.group_id))
    origin = (f"{man['split']} ({man.get('source', '?')} actions)" if man.get("split") else
              str(man.get("source") or "groups"))
    data = f"{origin}: {n_groups} groups, {len(table)} trajectories ({_rel(ctx.run_dir, gpath)})"
    how = f"--split {man['split']}" if man.get("split") else \
        f"--procedural {man.get('inputs', {}).get('paths', n_groups)}" if man.get("source") == "procedural" else ""
    sec.facts(provenance(ctx, gpath, data, None, f"bitnav data build {how} --out {gpath.name}".replace("  ", " "),
                         man.get("build_seconds")))
    cap = (f"Group {group} (path {info['source_id']}): the source (grey band) and its endpoint-preserving variants; "
           f"every one ends within {info['end_spread_m']:.2f} m of the group's mean end point")
    if execs:
        epath = res["executions"][0][0]
        sec.facts(provenance(ctx, epath, f"{execs.get('split', '?')}: path {execs.get('source_id')}", None,
                             f"bitnav eval cross-source --policies {' '.join(execs['executions'])} "
                             "(its executions of this path)"))
        cap += (f". Right: the same path executed by {len(execs['executions'])} follower settings beside its "
                f"official actions (grey band, {execs.get('split', '?')}), all dead-reckoned from their actions")
    else:
        sec.missing("No real executions (`group_executions.json`, written by the demo from VLN-CE data): "
                    "the right-hand panel is left out.")
    sec.figures([(out, cap)])
    return sec


def section_ablation(ctx: Context) -> Section:
    sec = Section("ablation", "Ablations (Fig. 3, Fig. 5, training recipes)")
    folders = [ctx.run_dir] + ([ctx.repo / "docs" / "ablation"] if ctx.repo else [])
    figs = []
    for names in ABLATION_FIGURES:  # each grid's figures from the first folder that has any of them
        folder = next((f for f in folders if any((f / n).is_file() for n in names)), None)
        for name in names:
            if folder is None or not (folder / name).is_file():
                continue
            src, out = folder / name, ctx.figure(f"ablation_{name}")
            if src.resolve() != out.resolve():
                shutil.copyfile(src, out)  # the run folder keeps its own copy for report.md
            figs.append((src, out))
    if not figs:
        sec.missing("No ablation figures (`bitnav ablate` writes arch_loss.png and feature_recall.png; "
                    "`bitnav ablate --grid recipe` writes recipes.png; docs/ablation/ holds the shipped ones).")
        return sec
    by_grid: dict[Path, list] = {}
    for src, out in figs:
        by_grid.setdefault(src.parent / ("recipes.json" if src.name == "recipes.png" else "ablation.json"),
                           []).append((src, out))
    for grid, pairs in by_grid.items():
        sec.facts(_grid_provenance(ctx, grid, pairs[0][0]))
        sec.figures([(out, _ablation_caption(src.name)) for src, out in pairs])
    return sec


def _grid_provenance(ctx: Context, grid: Path, fig: Path) -> list[tuple[str, str]]:
    """Data, step budget and time of an ablation grid from its JSON (if beside the figure)."""
    if not grid.is_file():
        return provenance(ctx, fig, None, None, "bitnav ablate", None)
    try:
        g = json.loads(grid.read_text())
    except (OSError, json.JSONDecodeError):
        return provenance(ctx, fig, None, None, "bitnav ablate", None)
    cfg, cells = g.get("config", {}), g.get("cells", [])
    steps = cells[0].get("steps", cfg.get("max_steps")) if cells else cfg.get("max_steps")
    secs = sum(float(c.get("wall_seconds", c.get("train_seconds", 0)) or 0) for c in cells)
    data = f"train {cfg.get('data')}, validation {cfg.get('val')}; {len(cells)} cells of {steps} steps"
    grid_flag = " --grid recipe" if grid.name == "recipes.json" else ""
    cmd = f"bitnav ablate{grid_flag} --data {cfg.get('data')} --val {cfg.get('val')} --steps {steps}"
    rows = provenance(ctx, fig, data, None, cmd, secs)
    rows[-1] = ("From", str(grid if ctx.repo is None else _rel(ctx.repo, grid)))
    return rows


def _ablation_caption(name: str) -> str:
    return {"arch_loss.png": "Fig. 3: test InfoNCE loss by encoder architecture and feature set",
            "feature_recall.png": "Fig. 5: within-group Recall@K by feature set (Bi-GRU)",
            "recipes.png": "Training recipes: random or hard-negative batches, augmented groups or groups with "
                           "real executions"}.get(name, name)


def _encoder_name(checkpoint: str) -> str:
    p = Path(str(checkpoint))
    return p.parent.name if p.name == "best" else p.name


def section_retrieval(ctx: Context) -> Section:
    sec = Section("retrieval", "Retrieval: within-group and cross-source")
    res = ctx.results
    if res["retrieval"]:
        by_data: dict[str, list] = {}
        for path, r in res["retrieval"]:
            by_data.setdefault(str(r.get("data")), []).append((path, r))
        for data, rows in by_data.items():
            names = [_encoder_name(r["checkpoint"]) for _, r in rows]
            head = "| metric | " + " | ".join(names) + " | end pose (nearest neighbour) |"
            lines = [head, "|---|" + "---|" * (len(names) + 1)]
            base = rows[0][1]["end_pose_baseline"]
            for k in RETRIEVAL_ROWS:
                if k in base:
                    lines.append(f"| {k} | " + " | ".join(f"{r[k]:.3f}" for _, r in rows) + f" | {base[k]:.3f} |")
            lines.append("| test InfoNCE | " + " | ".join(f"{r.get('infonce', float('nan')):.3f}" for _, r in rows)
                         + " | - |")
            pool = rows[0][1].get("pool")
            for path, r in rows:
                sec.facts(provenance(ctx, path, f"{data} ({pool} trajectories)", r["checkpoint"],
                                     f"bitnav eval retrieval --checkpoint {r['checkpoint']} --data {data} --json "
                                     f"{_rel(ctx.run_dir, path)}"))
            sec.table("\n".join(lines) + "\n", "Within-group retrieval (exact cosine nearest neighbours, query "
                                               "excluded) beside nearest neighbours on the dead-reckoned end pose")
    else:
        sec.missing("No within-group retrieval (the JSON of `bitnav eval retrieval --json`).")
    if res["cross_source"]:
        for path, x in res["cross_source"]:
            _cross_source_block(ctx, sec, path, x)
    else:
        sec.missing("No cross-source benchmark (the JSON of `bitnav eval cross-source --json`; needs VLN-CE "
                    "data with gt).")
    return sec


def _cross_source_block(ctx: Context, sec: Section, path: Path, x: dict) -> None:
    """Top-1 and MAP tables, execution statistics and the bar figure of one cross-source result."""
    policies = list(x["policies"])
    methods = [k for k in x["policies"][policies[0]] if k != "execution"]
    cks = x.get("checkpoints", {})
    sec.facts(provenance(ctx, path, f"{x.get('split', '?')}: {x['paths']} paths; queries: follower executions, "
                                    "gallery: official actions", ", ".join(cks.values()) or None,
                         "bitnav eval cross-source --checkpoint " + " ".join(cks.values()) +
                         f" --policies {' '.join(policies)} --json {_rel(ctx.run_dir, path)}"))
    held = _held_out(policies)
    for metric, name in (("top1", "top-1"), ("map", "MAP")):
        lines = ["| method | " + " | ".join(p + (" *" if p in held else "") for p in policies) + " |",
                 "|---|" + "---|" * len(policies)]
        for m in methods:
            lines.append(f"| {m} | " + " | ".join(f"{x['policies'][p][m][metric]:.3f}" for p in policies) + " |")
        sec.table("\n".join(lines) + "\n", f"Cross-source {name} by follower setting (* in no training group); "
                                           "end_pose and resampled_path are the geometric baselines")
    ex = ["| follower setting | identical to gt | median length ratio | median end diff (m) | p90 end diff (m) |",
          "|---|---|---|---|---|"]
    for p in policies:
        e = x["policies"][p]["execution"]
        ex.append(f"| {p} | {e['identical_to_gt']:.3f} | {e['median_length_ratio']:.3f} | "
                  f"{e['median_end_diff_m']:.3f} | {e['p90_end_diff_m']:.3f} |")
    sec.details("How far each follower's executions are from the official actions", "\n".join(ex) + "\n")
    out = ctx.figure(f"cross_source_{path.stem}.png")
    plot_cross_source_bars(x, out)
    sec.figures([(out, f"Cross-source top-1 by follower setting ({x['paths']} paths), every method beside the "
                       "end-pose baseline")])


def _qa_name(path: Path, r: dict) -> str:
    return str(r.get("protocol") or r.get("config", {}).get("protocol") or "random")


def _qa_queries(r: dict) -> list[str]:
    return list(next(iter(r["accuracy"].values())))


def _qa_facts(ctx: Context, path: Path, r: dict) -> list[tuple[str, str]]:
    cfg = r.get("config", {})
    answered = r.get("answered") or {s: len(v.get("index", [])) for s, v in r["per_item"].items()}
    data = (f"{r.get('source', '?')}; {r.get('trajectories', '?')} trajectories; answered: " +
            ", ".join(f"{SETUP_NAMES.get(s, s)} {n}" for s, n in answered.items()))
    ck = r.get("checkpoint") or cfg.get("checkpoint")
    proj = cfg.get("projector") or (r["projector"] if isinstance(r.get("projector"), str) else None)
    ck_text = f"{ck}" + (f", projector {proj}" if proj else "") + f"; language model {r.get('lm', '?')}"
    cmd = (f"bitnav eval qa --checkpoint {ck}" + (f" --projector {proj}" if proj else "") +
           f" --protocol {_qa_name(path, r)} --queries "
           f"{' '.join(_qa_queries(r))} --setups {' '.join(r['accuracy'])} --json {_rel(ctx.run_dir, path)}")
    rows = provenance(ctx, path, data, ck_text, cmd)
    rows.insert(-2, ("Replies", f"at most {r.get('max_new_tokens', '?')} new tokens, greedy; precision "
                     + ", ".join(f"{SETUP_NAMES.get(s, s)} {p}" for s, p in r.get("precision", {}).items())))
    return rows


def section_qa(ctx: Context) -> Section:
    sec = Section("qa", "Trajectory QA: Table I")
    if not ctx.results["qa"]:
        sec.missing("No QA result (the JSON of `bitnav eval qa --json`; needs the shipped projector and the "
                    "language model).")
        return sec
    for path, r in ctx.results["qa"]:
        queries = _qa_queries(r)
        bins = [tuple(b) for b in r.get("bins", BINS)]
        sec.text(f"Protocol {_qa_name(path, r)}")
        sec.facts(_qa_facts(ctx, path, r))
        by = "step" if _qa_name(path, r) == "r2r" else "length"
        sec.table(table_markdown(r["accuracy"], queries, bins),
                  f"Table I, protocol {_qa_name(path, r)}: accuracy by {by} bin and overall", grouped=True)
        sec.details("Per-answer accuracy and balanced accuracy", classes_markdown(r["accuracy"], queries))
    return sec


def section_fig7(ctx: Context) -> Section:
    sec = Section("fig7", "Fig. 7: prompt tokens and accuracy against length")
    if not ctx.results["qa"]:
        sec.missing("No QA result: Fig. 7 needs the JSON of `bitnav eval qa --json`.")
        return sec
    path, r = ctx.results["qa"][0]
    tok = r["tokens"]
    out = ctx.figure("fig7_tokens.png")
    plot_tokens(tok["qwen3"], tok["steps"], out, "input tokens per query (Qwen3 tokenizer)")
    q3 = tok["qwen3"]
    last = tok["steps"][-1]
    ratio = q3["text_history"][-1] / max(q3["bite"][-1], 1) if "bite" in q3 and "text_history" in q3 else None
    cap = f"Prompt tokens of one query after t steps, each setup (Qwen3 tokenizer; {_qa_queries(r)[0]})"
    if ratio:
        cap += f": at step {last}, BITE {q3['bite'][-1]}, text history {q3['text_history'][-1]} ({ratio:.1f}x)"
    sec.facts(provenance(ctx, path, "one random trajectory (seed 0), prefixes 1-" + str(last), None,
                         "bitnav eval qa (its token counts; no model run)", step="qa_tokens"))
    sec.figures([(out, cap)])
    for path, r in ctx.results["qa"]:
        name = _qa_name(path, r)
        figs = []
        for q in _qa_queries(r):
            out = ctx.figure(f"fig7_accuracy_{name}_{q}.png")
            plot_accuracy(r["per_item"], r["lengths"], q, out)
            figs.append((out, f"{q}, protocol {name}: accuracy against "
                              f"{'the step along real paths' if name == 'r2r' else 'trajectory length'}, "
                              "LOWESS (frac 0.2), kept inside [0, 1]; mean accuracy in the legend"))
        sec.text(f"Accuracy against length, protocol {name} ({_rel(ctx.run_dir, path)})")
        sec.figures(figs)
    return sec


def section_streaming(ctx: Context) -> Section:
    sec = Section("streaming", "Streaming memory: latency against the step")
    if not ctx.results["streaming"]:
        sec.missing("No streaming latency (the demo's streaming.json, or `bitnav bench --only streaming --json`).")
        return sec
    for path, obj in ctx.results["streaming"]:
        steps, series, facts = streaming_series(obj)
        out = ctx.figure(f"streaming_{path.stem}.png")
        env = facts.get("environment") or {}
        title = f"memory step latency ({facts.get('threads') or '?'} thread{'s' if facts.get('threads') != 1 else ''})"
        plot_streaming(steps, series, out, title)
        encs = facts.get("encoders") or {}
        cmd = "bitnav demo (its streaming sweep)" if obj.get("format") == STREAMING_FORMAT else \
            "bitnav bench --only streaming --json " + _rel(ctx.run_dir, path)
        reps = f"median of {facts['repeats']} steps" if facts.get("repeats") else "median of the bench's repeats"
        sec.facts(provenance(ctx, path, f"one random trajectory of {max(steps)} steps (seed {facts.get('seed', 0)}); "
                                        f"{reps} at each t",
                             ", ".join(f"{k}: {v}" for k, v in encs.items()) or None, cmd,
                             facts.get("seconds")))
        pick = [t for t in steps if t in (10, 124, 1000)] or steps[:: max(1, len(steps) // 4)]
        lines = ["| method | " + " | ".join(f"t = {t}" for t in pick) + " |", "|---|" + "---|" * len(pick)]
        for label, ms in series.items():
            lines.append(f"| {label} | " + " | ".join(f"{ms[steps.index(t)]:.3g} ms" for t in pick) + " |")
        sec.table("\n".join(lines) + "\n", "Milliseconds per step")
        sec.figures([(out, "Milliseconds per step (one step() and the read-out of the memory vector) against t"
                           + (f"; {env.get('cpus')} CPUs, torch {env.get('torch')}" if env else ""))])
    return sec


SECTIONS = (section_overview, section_groups, section_ablation, section_retrieval, section_qa, section_fig7,
            section_streaming)


# ---------------------------------------------------------------- rendering
CSS = """
body{font:15px/1.45 "DejaVu Sans",system-ui,sans-serif;color:#1c2128;max-width:1240px;margin:0 auto;
 padding:20px 28px 60px;background:#fff}
h1{font-size:26px;margin:4px 0 2px} h2{font-size:20px;border-bottom:2px solid #dfe3e8;padding-bottom:4px;
 margin:34px 0 10px} p.lead{color:#57606a;margin:0 0 12px}
nav{font-size:14px;margin:8px 0 4px} nav a{margin-right:14px;color:#0b5cad;text-decoration:none}
table{border-collapse:collapse;font-size:12.5px;margin:4px 0 2px;font-variant-numeric:tabular-nums}
th,td{border:1px solid #d0d7de;padding:3px 7px;text-align:left;vertical-align:top}
th{background:#f2f4f7;font-weight:600;text-align:center} th:first-child{text-align:left} td.num{text-align:right}
.cap{font-size:13px;color:#444c56;margin:12px 0 2px;font-weight:600}
.scroll{overflow-x:auto;max-width:100%}
dl.facts{display:grid;grid-template-columns:max-content 1fr;gap:1px 12px;background:#f6f8fa;
 border-left:4px solid #8aa4c8;padding:6px 12px;margin:10px 0;font-size:13px}
dl.facts dt{font-weight:600;color:#3b4450} dl.facts dd{margin:0;word-break:break-word}
.missing{background:#fff8e1;border-left:4px solid #d9a400;padding:6px 12px;margin:10px 0;font-size:13.5px}
.sub{font-weight:600;margin:18px 0 4px;font-size:15.5px}
.figs{display:flex;flex-wrap:wrap;gap:14px;align-items:flex-start}
figure{margin:8px 0;flex:1 1 560px;max-width:100%} figure.half{flex:1 1 480px;max-width:calc(50% - 7px)}
figure img{max-width:100%;height:auto;border:1px solid #e1e4e8;display:block}
figcaption{font-size:12.5px;color:#444c56;margin-top:4px}
code{font:12px "DejaVu Sans Mono",monospace;background:#eff1f3;padding:1px 4px;border-radius:3px;
 overflow-wrap:anywhere}
details{margin:6px 0 10px;font-size:13px} summary{cursor:pointer;color:#0b5cad}
"""
# The browser may fetch nothing: images only from data: URIs, styles only inline.
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def _inline(text: str) -> str:
    """Escaped text with `code` and **bold** spans."""
    out = html.escape(text, quote=False)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    return re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", out)


_NUMBER = re.compile(r"^\**[-+]?(\d[\d,]*\.?\d*|\.\d+)(e[-+]?\d+)?( ?(ms|s|m|x))?\**$|^-$")


def _cells(line: str) -> list[str]:
    line = line.strip().strip("|")
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line)]


def table_html(markdown: str, grouped: bool = False) -> str:
    """A Markdown pipe table as HTML. With ``grouped``, a header whose cells read "GROUP NAME"
    with repeated groups (Table I: "15-35 BITE", "15-35 w/o Hist.", ...) becomes two rows."""
    lines = [ln for ln in markdown.strip().splitlines() if ln.strip().startswith("|")]
    head, body = _cells(lines[0]), [_cells(ln) for ln in lines[2:]]
    parts = [h.split(" ", 1) for h in head[1:]]
    groups = [p[0] for p in parts]
    grouped = grouped and all(len(p) == 2 for p in parts) and len(set(groups)) < len(groups)
    rows = []
    if grouped:
        top = [f'<th rowspan="2">{_inline(head[0])}</th>']
        i = 0
        while i < len(groups):
            j = i
            while j < len(groups) and groups[j] == groups[i]:
                j += 1
            top.append(f'<th colspan="{j - i}" class="group">{_inline(groups[i])}</th>')
            i = j
        rows.append("<tr>" + "".join(top) + "</tr>")
        rows.append("<tr>" + "".join(f"<th>{_inline(p[1])}</th>" for p in parts) + "</tr>")
    else:
        rows.append("<tr>" + "".join(f"<th>{_inline(h)}</th>" for h in head) + "</tr>")
    for r in body:
        rows.append("<tr>" + "".join(f'<td class="num">{_inline(c)}</td>' if _NUMBER.match(c) else
                                     f"<td>{_inline(c)}</td>" for c in r) + "</tr>")
    return '<div class="scroll"><table>' + "".join(rows) + "</table></div>"


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def render_html(sections: list[Section], title: str, subtitle: str) -> str:
    """The page: inline CSS, a content-security policy that allows no fetch, figures as data: URIs."""
    nav = "".join(f'<a href="#{s.key}">{html.escape(s.title.split(":")[0])}</a>' for s in sections)
    body = [f"<h1>{html.escape(title)}</h1>", f'<p class="lead">{_inline(subtitle)}</p>', f"<nav>{nav}</nav>"]
    for s in sections:
        body.append(f'<h2 id="{s.key}">{html.escape(s.title)}</h2>')
        for b in s.blocks:
            kind = b[0]
            if kind == "text":
                body.append(f'<p class="sub">{_inline(b[1])}</p>')
            elif kind == "facts":
                body.append('<dl class="facts">' + "".join(
                    f"<dt>{html.escape(k)}</dt><dd>" + (f"<code>{html.escape(v)}</code>" if k.startswith("Command")
                                                       else _inline(v)) + "</dd>" for k, v in b[1]) + "</dl>")
            elif kind == "table":
                if b[2]:
                    body.append(f'<p class="cap">{_inline(b[2])}</p>')
                body.append(table_html(b[1], b[3]))
            elif kind == "details":
                body.append(f"<details><summary>{_inline(b[1])}</summary>{table_html(b[2])}</details>")
            elif kind == "figures":
                cls = ' class="half"' if len(b[1]) > 1 else ""
                body.append('<div class="figs">' + "".join(
                    f'<figure{cls}><img src="{_data_uri(p)}" alt="{html.escape(c, quote=True)}">'
                    f"<figcaption>{_inline(c)}</figcaption></figure>" for p, c in b[1]) + "</div>")
            elif kind == "missing":
                body.append(f'<div class="missing">{_inline(b[1])}</div>')
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")


def render_markdown(sections: list[Section], title: str, subtitle: str, run_dir: Path) -> str:
    """The same content in Markdown; figures by their path relative to the run folder."""
    out = [f"# {title}", "", subtitle, ""]
    for s in sections:
        out += [f"## {s.title}", ""]
        for b in s.blocks:
            kind = b[0]
            if kind == "text":
                out += [f"**{b[1]}**", ""]
            elif kind == "facts":
                out += [f"- {k}: " + (f"`{v}`" if k.startswith("Command") else v) for k, v in b[1]] + [""]
            elif kind == "table":
                out += ([f"*{b[2]}*", ""] if b[2] else []) + [b[1].rstrip(), ""]
            elif kind == "details":
                out += [f"*{b[1]}*", "", b[2].rstrip(), ""]
            elif kind == "figures":
                for p, c in b[1]:
                    alt = c.replace("[", "(").replace("]", ")")  # brackets would end the alt text
                    out += [f"![{alt}]({_rel(run_dir, p)})", "", f"*{c}*", ""]
            elif kind == "missing":
                out += [f"> {b[1]}", ""]
    return "\n".join(out)


def external_references(page: str) -> list[str]:
    """Anything in ``page`` that would make a browser fetch from outside the file."""
    return sorted({m.group(0)[:80] for m in _EXTERNAL.finditer(page)})


def write_report(run_dir: str | Path) -> dict:
    """Write ``report.html`` and ``report.md`` in ``run_dir`` from the results it holds.

    Figures drawn from the results go to ``run_dir/figures/``. Returns the paths, which
    sections had their inputs (``sections``: key -> True/False) and the figure count.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run folder")
    results = find_results(run_dir)
    steps = results["steps"][0][1] if results["steps"] else None
    ctx = Context(run_dir, run_dir / FIGURES, results, steps, repo_root())
    sections = [make(ctx) for make in SECTIONS]
    data = (steps or {}).get("data", {})
    title = "BIT-Nav run report"
    subtitle = (f"{run_dir.name}: " + ("real R2R VLN-CE data" if data.get("kind") == "vlnce" else
                                       "procedural data" if data.get("kind") == "procedural" else "results found")
                + (f", {_seconds(steps.get('total_seconds'))} wall time" if steps else "")
                + ". Each section names the data, checkpoint and command that produced it.")
    page = render_html(sections, title, subtitle)
    bad = external_references(page)
    if bad:  # a bug here, not the user's input: the page must stand alone
        raise RuntimeError(f"the report would fetch from outside the file: {bad[:3]}")
    write_text(run_dir / "report.html", page)
    write_text(run_dir / "report.md", render_markdown(sections, title, subtitle, run_dir))
    n_figs = sum(len(b[1]) for s in sections for b in s.blocks if b[0] == "figures")
    return {"html": str(run_dir / "report.html"), "md": str(run_dir / "report.md"),
            "sections": {s.key: not s.empty for s in sections}, "figures": n_figs,
            "bytes": len(page.encode())}
