"""The memory on a robot: cross-source retrieval when the memory reads measured poses.

Each path's follower commands (the ``reference`` source: the default waypoint follower on the
reference path) are executed by a :class:`~bitnav.data.robot.MotionModel`; the memory reads
the measured poses through :func:`~bitnav.features.motion.motion_features_from_poses` (the
commands set its action flags, as on a robot that knows what it sent). The gallery is the
official gt actions of every path on the lattice; a query is right when its own path's gt is
the nearest item. Beside the encoder, the two oracles that need no learning: the end pose
from the measured odometry, and the end pose dead-reckoned from the commands, each matched
to the gallery's end poses (nearest neighbour, as the cross-source end-pose baseline).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..data.robot import PRESETS, execute_many, get_model, scaled
from ..features.motion import end_pose, motion_features_from_poses
from ..models.encoder import TrajectoryEncoder, pad_features
from .cross_source import rank_metrics

DEFAULT_PRESETS = tuple(PRESETS)


@torch.no_grad()
def encoder_output(model: TrajectoryEncoder, features: Sequence[np.ndarray], output: str = "z") -> torch.Tensor:
    """The encoder's ``output`` (z, hidden, pooled) for feature arrays (T_i, F), one batch."""
    model.eval()
    x, lengths = pad_features(list(features))
    return getattr(model(x.to(model.device), lengths), output)


def embed_features(model: TrajectoryEncoder, features: Sequence[np.ndarray], batch_size: int = 256) -> np.ndarray:
    """z of each feature array (T_i, F), in input order (similar lengths batched together)."""
    order = np.argsort([len(f) for f in features], kind="stable")
    out = np.empty((len(features), model.config.output_dim("z")), np.float32)
    for s in range(0, len(order), batch_size):
        idx = order[s:s + batch_size]
        out[idx] = encoder_output(model, [features[i] for i in idx]).float().cpu().numpy()
    return out


def robustness(encoders: dict[str, TrajectoryEncoder], commands: Sequence[np.ndarray], gallery: Sequence[np.ndarray],
               presets: Sequence[str] = DEFAULT_PRESETS, levels: Sequence[float] = (1.0,), seed: int = 0) -> dict:
    """Top-1 / top-5 / MAP of every method for every preset (and noise level) on one set of
    paths: ``commands[i]`` executed, ``gallery[i]`` its path's gt actions."""
    target = np.arange(len(gallery))
    g_pose = end_pose(list(gallery))
    g_emb = {n: m.embed_actions(list(gallery)) for n, m in encoders.items()}
    on_commands = {n: rank_metrics(m.embed_actions(list(commands)), g_emb[n], target) for n, m in encoders.items()}
    command_oracle = rank_metrics(end_pose(list(commands)), g_pose, target, "euclidean")
    rows = []
    for name in presets:
        base = get_model(name)
        for level in levels:
            model = base if level == 1.0 else scaled(base, level)
            runs = execute_many(commands, model, seed)
            feats = {fs: [motion_features_from_poses(e.measured_poses, e.commands, fs) for e in runs]
                     for fs in {m.config.feature_set for m in encoders.values()} | {"7d"}}
            measured_end = np.stack([f[-1, :4] for f in feats["7d"]]).astype(np.float32)  # c_x, c_y, sin, cos
            true_end = np.stack([motion_features_from_poses(e.true_poses, e.commands)[-1, :4] for e in runs])
            row = {"preset": name, "level": level, "model": model.to_dict(),
                   "odometry_oracle": _short(rank_metrics(measured_end, g_pose, target, "euclidean")),
                   "command_oracle": _short(command_oracle),
                   "true_end_drift_m": _quantiles(np.linalg.norm(true_end[:, :2] - end_pose(list(commands))[:, :2], axis=1)),
                   "odometry_error_m": _quantiles(np.linalg.norm(measured_end[:, :2] - true_end[:, :2], axis=1))}
            for n, m in encoders.items():
                row[f"{n}/measured"] = _short(rank_metrics(embed_features(m, feats[m.config.feature_set]), g_emb[n], target))
                row[f"{n}/commands"] = _short(on_commands[n])
            rows.append(row)
    return {"paths": len(gallery), "seed": seed, "rows": rows}


def _short(metrics: dict) -> dict:
    return {k: metrics[k] for k in ("top1", "top5", "mean_rank", "map")}


def _quantiles(x: np.ndarray) -> dict:
    return {"p50": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def robustness_table(result: dict, encoders: Sequence[str]) -> str:
    """Markdown: a row per preset and level, top-1 of each memory on the measured poses, the
    two oracles, and the first memory on the commands."""
    encoders = [encoders] if isinstance(encoders, str) else list(encoders)
    first = encoders[0]
    heads = [f"memory on measured poses ({e})" if len(encoders) > 1 else "memory on measured poses" for e in encoders]
    lines = [f"cross-source top-1 over {result['paths']} paths (query: the commands executed by the motion model; "
             "gallery: gt actions on the lattice)", "",
             "| motion model | level | " + " | ".join(heads) + " | odometry oracle (end pose) | memory on the commands "
             "| command oracle (end pose) | true drift p50 / p90 (m) |",
             "|---|---|" + "---|" * len(encoders) + "---|---|---|---|"]
    for r in result["rows"]:
        d = r["true_end_drift_m"]
        cells = " | ".join(f"{r[f'{e}/measured']['top1']:.3f}" for e in encoders)
        lines.append(f"| {r['preset']} | {r['level']:g} | {cells} | "
                     f"{r['odometry_oracle']['top1']:.3f} | {r[f'{first}/commands']['top1']:.3f} | "
                     f"{r['command_oracle']['top1']:.3f} | {d['p50']:.2f} / {d['p90']:.2f} |")
    return "\n".join(lines) + "\n"


def plot_robustness(result: dict, encoders: Sequence[str], path) -> None:
    """Top-1 of each memory beside the oracles: against the motion model (in the order given)
    with one noise level, and against the noise level, a panel per preset, with several."""
    from ..plotting import pyplot, save_figure

    encoders = [encoders] if isinstance(encoders, str) else list(encoders)
    plt = pyplot()
    rows = result["rows"]
    lines = [(f"{e}/measured", f"memory on measured poses ({e})" if len(encoders) > 1 else "memory on measured poses",
              "o-") for e in encoders]
    lines += [("odometry_oracle", "odometry oracle (end pose)", "s--"),
              (f"{encoders[0]}/commands", "memory on the commands", "^:"),
              ("command_oracle", "command oracle (end pose)", "v:")]
    presets = list(dict.fromkeys(r["preset"] for r in rows))
    if len(rows) > len(presets):  # a sweep: accuracy against the noise level, a panel per preset
        cols = min(4, len(presets))
        n_rows = (len(presets) + cols - 1) // cols
        fig, axes = plt.subplots(n_rows, cols, figsize=(3.2 * cols, 2.6 * n_rows + 0.4), squeeze=False, sharey=True)
        for ax, name in zip(axes.flat, presets):
            mine = [r for r in rows if r["preset"] == name]
            for key, label, style in lines:
                ax.plot([r["level"] for r in mine], [r[key]["top1"] for r in mine], style, label=label, ms=4)
            ax.set_title(name, fontsize=9)
            ax.set_ylim(0, 1.02)
            ax.set_xlabel("noise level (x the preset)", fontsize=8)
            ax.grid(alpha=0.3)
        for ax in axes.flat[len(presets):]:
            ax.axis("off")
        axes[0, 0].set_ylabel("cross-source top-1")
        axes[0, 0].legend(fontsize=6, loc="lower left")  # the first panel is exact or mild: its lower half is free
        fig.suptitle(f"{result['paths']} val_unseen paths, motion models of bitnav.data.robot", fontsize=10)
        save_figure(fig, path)
        return
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows)), 4))
    for key, label, style in lines:
        ax.plot(x, [r[key]["top1"] for r in rows], style, label=label)
    ax.set_xticks(x, [r["preset"] for r in rows], rotation=30, ha="right")
    ax.set_ylim(0, 1.02)
    ax.set_ylabel("cross-source top-1")
    ax.set_title(f"{result['paths']} val_unseen paths, motion models of bitnav.data.robot")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path)


# ---------------------------------------------------------------- questions under noise

def robustness_qa(tlm, commands: Sequence[np.ndarray], presets: Sequence[str], queries: Sequence[str] = ("q1",),
                  every: int = 10, seed: int = 0, batch_size: int = 16, bf16: bool = False,
                  progress: bool = False) -> dict:
    """Accuracy of the shipped pair's answers along real paths executed by each motion model:
    the prefixes every ``every`` steps (as the r2r QA protocol), the memory built from the
    measured poses, the truth from the true poses (:func:`~bitnav.queries.answer_from_poses`).
    Beside it, the same pair on the commands alone, and the two oracles: the exact answer from
    the measured odometry, and from the commands. Wilson 95 % intervals (the prefixes of one
    path are not independent: read them as a lower bound on the spread)."""
    from tqdm.auto import tqdm

    from ..bridge.prompts import user_text
    from ..queries import QUERIES, answer_from_poses
    from .qa import parse_answer

    items = [(i, t) for i, a in enumerate(commands) for t in range(every, len(a) + 1, every)]
    rows = []
    for name in presets:
        runs = execute_many(commands, get_model(name), seed)
        feats = [motion_features_from_poses(r.measured_poses[:t + 1], r.commands[:t], tlm.encoder.config.feature_set)
                 for i, t in items for r in [runs[i]]]
        for q in queries:
            question = QUERIES[q].question
            prompts = [tlm.format_prompt(user_text("bite", question, actions=commands[i][:t])) for i, t in items]
            truth = [answer_from_poses(q, commands[i][:t], runs[i].true_poses[:t + 1])[1] for i, t in items]
            odometry = [answer_from_poses(q, commands[i][:t], runs[i].measured_poses[:t + 1])[0] for i, t in items]
            lattice = [QUERIES[q].answer(np.asarray(commands[i][:t]), tlm.encoder.kinematics)[0] for i, t in items]
            replies = {"memory on measured poses": [], "memory on the commands": []}
            for s in tqdm(range(0, len(items), batch_size), desc=f"{name}/{q}", unit="batch", disable=not progress):
                part = range(s, min(s + batch_size, len(items)))
                inputs = encoder_output(tlm.encoder, [feats[k] for k in part], tlm.projector.config.input)
                e_measured = tlm.projector(inputs.to(tlm.device))
                e_commands = tlm.trajectory_vectors([commands[items[k][0]][:items[k][1]] for k in part])
                for key, e in (("memory on measured poses", e_measured), ("memory on the commands", e_commands)):
                    replies[key] += tlm.generate([prompts[k] for k in part], e, autocast_bf16=bf16)
            answers = {k: [parse_answer(q, r) for r in v] for k, v in replies.items()}
            answers.update({"odometry oracle": odometry, "command oracle": lattice})
            rows.append({"preset": name, "query": q, "n": len(items), "paths": len(commands),
                         **{k: _accuracy(v, truth) for k, v in answers.items()},
                         # per prefix, for reading where the errors lie: (path, t), the true
                         # heading turned since the start (degrees, in [-180, 180)), the truth, each answer
                         "items": [list(it) for it in items], "true_heading_deg": [_heading(runs[i].true_poses[:t + 1])
                                                                                   for i, t in items],
                         "truth": [sorted(t) for t in truth], "answers": answers})
    return {"every": every, "seed": seed, "rows": rows}


def _heading(poses: np.ndarray) -> float:
    from ..queries import turned_degrees

    return round((turned_degrees(poses) + 180.0) % 360.0 - 180.0, 3)


def _accuracy(answers: Sequence, truth: Sequence[frozenset]) -> dict:
    from .navigation import wilson_interval

    right = int(sum(a is not None and a in t for a, t in zip(answers, truth)))
    return {"accuracy": right / len(truth), "ci95": wilson_interval(right, len(truth)), "right": right}


Q1_EDGES_DEG = (7.5, 172.5)  # |heading| at which Q1's answer changes (half a lattice turn from 0 and 180)
EDGE_BINS_DEG = (0.0, 2.0, 4.0, 7.5, 30.0, 180.0)


def q1_edge_accuracy(row: dict, source: str = "memory on measured poses") -> list[dict]:
    """Accuracy of ``source``'s Q1 answers of a QA row by the true heading's distance to the
    nearest Q1 edge, in :data:`EDGE_BINS_DEG` bins: where a memory's heading is too coarse."""
    h = np.abs(np.asarray(row["true_heading_deg"], float))
    dist = np.abs(h[:, None] - np.asarray(Q1_EDGES_DEG)[None, :]).min(axis=1)
    right = np.array([a in t for a, t in zip(row["answers"][source], row["truth"])])
    out = []
    for lo, hi in zip(EDGE_BINS_DEG[:-1], EDGE_BINS_DEG[1:]):
        m = (dist >= lo) & (dist < hi) if hi < EDGE_BINS_DEG[-1] else dist >= lo
        out.append({"from_deg": lo, "to_deg": hi, "n": int(m.sum()),
                    "accuracy": float(right[m].mean()) if m.any() else None})
    return out


def robustness_qa_table(result: dict) -> str:
    keys = ("memory on measured poses", "odometry oracle", "memory on the commands", "command oracle")
    lines = [f"answers along {result['rows'][0]['paths']} real paths (prefixes every {result['every']} steps), "
             "truth from the true poses; accuracy [Wilson 95 %]", "",
             "| motion model | query | n | " + " | ".join(keys) + " |", "|---|---|---|" + "---|" * len(keys)]
    for r in result["rows"]:
        cells = [f"{r[k]['accuracy']:.3f} [{r[k]['ci95'][0]:.3f}, {r[k]['ci95'][1]:.3f}]" for k in keys]
        lines.append(f"| {r['preset']} | {r['query']} | {r['n']} | " + " | ".join(cells) + " |")
    q1 = [r for r in result["rows"] if r["query"] == "q1" and "true_heading_deg" in r]
    if q1:
        bins = q1_edge_accuracy(q1[0])
        lines += ["", "Q1 of the memory on measured poses by the true heading's distance to Q1's nearest edge "
                  "(±7.5°, ±172.5°): accuracy (prefixes)", "",
                  "| motion model | " + " | ".join(f"{b['from_deg']:g}-{b['to_deg']:g}°" for b in bins) + " |",
                  "|---|" + "---|" * len(bins)]
        for r in q1:
            cells = [f"{b['accuracy']:.3f} ({b['n']})" if b["n"] else "- (0)" for b in q1_edge_accuracy(r)]
            lines.append(f"| {r['preset']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
