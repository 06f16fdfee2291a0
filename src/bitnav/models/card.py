"""Model cards: a README.md in every saved model folder, written from measured figures.

A card says what the model is, how it was trained (the command), what it measured and on
which data (each figure with the command that printed it), and how to load it. Cards are
generated from the JSON files of the run, never typed by hand, so they cannot drift from
the numbers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ..io import write_text


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table; floats with 4 decimals."""
    fmt = lambda v: f"{v:.4f}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def write_model_card(folder: str | Path, title: str, summary: str, sections: dict[str, str],
                     load: str, tags: Sequence[str] = ("bitnav", "trajectory-memory", "r2r")) -> Path:
    """Write ``folder/README.md``: YAML front matter (Hugging Face card style), a summary,
    one section per entry of ``sections`` (heading -> Markdown) and a loading snippet."""
    folder = Path(folder)
    parts = ["---", "library_name: bitnav", "tags:"] + [f"- {t}" for t in tags] + ["---", "", f"# {title}", "",
                                                                                   summary.strip(), ""]
    for heading, body in sections.items():
        parts += [f"## {heading}", "", body.strip(), ""]
    parts += ["## Loading", "", "```python", load.strip(), "```", ""]
    write_text(folder / "README.md", "\n".join(parts))
    return folder / "README.md"


def _read(folder: Path, name: str) -> dict | None:
    import json

    p = folder / name
    return json.loads(p.read_text()) if p.exists() else None


def _z_words(cfg: dict) -> str:
    """What z is, for a card: its size, and the heading slot if there is one."""
    embed, slot = cfg.get("embed_dim", 128), cfg.get("heading_dims", 0)
    if not slot:
        return f"{embed}-D unit vector z"
    reads = (", read from the last feature row's heading (sin, cos)" if cfg.get("slot_input") == "heading" else "")
    return (f"{embed + slot}-D unit vector z ({embed} dimensions of u, then a {slot}-D end-heading slot{reads} at norm "
            f"{cfg.get('heading_scale')}, so that cosine similarity sees it at weight {cfg.get('heading_scale') ** 2:g})")


def encoder_card(folder: str | Path, train_command: str) -> Path:
    """The card of a shipped encoder folder, from the JSON results saved beside its weights:
    ``train_results.json``, ``val_unseen_retrieval.json``, ``cross_source.json``, ``probes.json``."""
    folder = Path(folder)
    cfg = (_read(folder, "config.json") or {}).get("encoder", {})
    train = _read(folder, "train_results.json") or {}
    step = (_read(folder, "config.json") or {}).get("step")
    which = ("its last step (a run without validation)" if not train.get("best") else
             f"the checkpoint with the best validation Recall@9 (step {train.get('best_step', '?')})"
             if step is None or step == train.get("best_step") else
             f"the checkpoint of step {step}, the end of the run (best validation Recall@9 at step "
             f"{train.get('best_step', '?')}: {train.get('best', {}).get('recall@9', float('nan')):.4f})")
    sections = {"Training": f"```bash\n{train_command.strip()}\n```\n\n"
                            f"{train.get('global_step', '?')} optimiser steps, {train.get('train_seconds', '?')} s "
                            f"of training steps on 2 CPU cores; {which}."}
    ret = _read(folder, "val_unseen_retrieval.json")
    if ret:
        base = ret["end_pose_baseline"]
        rows = [(k, ret[k], base[k]) for k in ("recall@1", "recall@5", "recall@9", "map@r")]
        sections["Within-group retrieval (val_unseen groups)"] = (
            f"`bitnav eval retrieval --checkpoint {folder} --data data/r2r_val_unseen_groups.parquet` "
            f"({ret['pool']} trajectories: the official actions of each path and its augmented variants)\n\n"
            + markdown_table(("metric", "encoder", "end-pose nearest neighbour"), rows))
    xs = _read(folder, "cross_source.json")
    if xs:
        name = next(iter(xs["checkpoints"]))
        rows = [(p, r[f"{name}/z"]["top1"], r[f"{name}/pooled"]["top1"], r["end_pose"]["top1"],
                 r["resampled_path"]["top1"]) for p, r in xs["policies"].items()]
        sections["Cross-source retrieval (real executions, val_unseen)"] = (
            f"`bitnav eval cross-source --checkpoint {folder}`: each path's execution by the waypoint follower "
            f"is the query, the official actions of all {xs['paths']} paths the gallery; top-1.\n\n"
            + markdown_table(("follower policy", "z", "pooled", "end-pose NN", "resampled-path NN"), rows))
    probes = _read(folder, "probes.json")
    if probes:
        rows = [(o, probes[o]["q1"], probes[o]["q2"]) for o in ("z", "pooled", "majority") if o in probes]
        sections["Linear probes (Sec. IV-C protocol)"] = (
            f"`bitnav eval probe --checkpoint {folder}`\n\n" + markdown_table(("input", "Q1", "Q2"), rows))
    rob = _read(folder, "robustness.json")
    if rob:
        name = next(k.split("/")[0] for k in rob["rows"][0] if k.endswith("/measured"))
        rows = [(r["preset"] if r["level"] == 1.0 else f"{r['preset']} x{r['level']:g}", r[f"{name}/measured"]["top1"],
                 r["odometry_oracle"]["top1"], r["command_oracle"]["top1"]) for r in rob["rows"]]
        sections["On a robot: measured, noisy poses (val_unseen)"] = (
            f"`bitnav eval robustness --checkpoint {folder}`: each path's follower commands executed by a motion "
            "model of `bitnav.data.robot`, the memory stepped with the measured poses (and the commands); the "
            f"gallery is the official actions of all {rob['paths']} paths on the lattice; top-1.\n\n"
            + markdown_table(("motion model", "memory", "odometry oracle (end pose)", "command oracle (end pose)"), rows))
    arch = cfg.get("arch", "?")
    reads = ("a robot's measured poses together with the commands it sent (both channels; on the R2R lattice, "
             "forward 0.25 m and turns of 15 degrees, they agree)" if cfg.get("feature_set") == "7d_cmd" else
             "action sequences on the R2R lattice (forward 0.25 m, turns of 15 degrees)")
    summary = (f"BITE trajectory encoder ({arch}, {cfg.get('feature_set', '?')} motion features, "
               f"{cfg.get('num_layers', '?')} layers of {cfg.get('hidden_size', '?')}): {reads} to a {_z_words(cfg)}; "
               "trained with multi-positive InfoNCE on R2R train groups. Memory mode: "
               f"{'incremental (O(1) a step)' if arch in ('gru', 'lstm') else 'exact (re-reads the prefix)'}.")
    load = (f'from bitnav.models import TrajectoryEncoder\nfrom bitnav.memory import TrajectoryMemory\n\n'
            f'encoder = TrajectoryEncoder.from_pretrained("{folder}")\nmemory = TrajectoryMemory(encoder)\n'
            'memory.step("forward")\nz = memory.embedding("z")')
    return write_model_card(folder, folder.name, summary, sections, load)


def projector_card(folder: str | Path, align_command: str, qa_json: str | Path | None = None,
                   encoder: str = "models/bite_r2r_7d_gru_route", step: int | None = None) -> Path:
    """The card of a shipped projector folder, from ``projector_config.json``,
    ``align_results.json`` and (optionally) a QA result. ``step``: the folder holds the
    checkpoint of that step rather than the run's best/."""
    import json

    folder = Path(folder)
    meta = _read(folder, "projector_config.json") or {}
    cfg = meta.get("projector", {})
    res = _read(folder, "align_results.json") or {}
    sections = {"Alignment": f"```bash\n{align_command.strip()}\n```\n\n{res.get('global_step', '?')} steps, "
                             f"{res.get('train_seconds', '?')} s of training steps on 2 CPU cores; best validation "
                             f"at step {res.get('best_step', '?')}: "
                             + ", ".join(f"{k} {v:.3f}" for k, v in (res.get("best") or {}).items()
                                         if not k.endswith("_balanced"))}
    if step is not None:
        val = meta.get("val") or {}
        sections["Alignment"] += (f". Shipped: the checkpoint of step {step}, not best/"
                                  + (": " + ", ".join(f"{k} {val[k]:.3f}" for k in ("q1", "q2", "mean") if k in val)
                                     if val else ""))
    if qa_json and Path(qa_json).exists():
        qa = json.loads(Path(qa_json).read_text())
        setups = list(qa["accuracy"])
        first = qa["accuracy"][setups[0]]
        balanced = all("balanced" in first[q] for q in first)  # results before per-class scoring lack it
        rows = [(q, *[qa["accuracy"][s][q]["overall"] for s in setups],
                 *([qa["accuracy"][s][q]["balanced"] for s in setups] if balanced else [])) for q in first]
        sections[f"Trajectory QA ({qa.get('source', '')})"] = (
            f"`bitnav eval qa` ({qa['trajectories']} trajectories); accuracy"
            + (", then balanced accuracy" if balanced else "") + "\n\n"
            + markdown_table(("query", *setups, *([f"{s} (bal.)" for s in setups] if balanced else [])), rows))
    summary = (f"Projector of Eq. (16) (Linear-GELU-Linear, {cfg.get('hidden_dim', '?')} hidden) from the "
               f"{cfg.get('input', '?')} output ({cfg.get('in_dim', '?')}-D) into {cfg.get('lm_name', '?')} "
               f"({cfg.get('out_dim', '?')}-D): one soft token for the whole path. Only the projector was trained.")
    load = ('from bitnav.bridge.alignment import TrajectoryLM\n\n'
            f'model = TrajectoryLM.from_pretrained("{folder}")  # + its encoder, {encoder}, and the language model')
    return write_model_card(folder, folder.name, summary, sections, load)


def fixed_inputs() -> list:
    """Nine fixed trajectories (lengths 20 to 124, seed 0): the regression input of every shipped model."""
    from ..data.procedural import evaluation_trajectories

    return evaluation_trajectories(per_length=1)[::13]


def fixed_input_record(encoder) -> dict:
    """What a shipped encoder gives on :func:`fixed_inputs`: z and pooled, rounded to 1e-6."""
    trajs = fixed_inputs()
    return {"lengths": [len(t) for t in trajs],
            "z": [[round(float(v), 6) for v in row] for row in encoder.embed_actions(trajs, output="z")],
            "pooled_sum": [round(float(v), 5) for v in encoder.embed_actions(trajs, output="pooled").sum(1)]}


def projector_fixed_input_record(encoder, projector) -> dict:
    """What a shipped projector makes of the encoder's output on :func:`fixed_inputs`: the
    token's norm and first eight values, rounded."""
    import torch

    trajs = fixed_inputs()
    source = projector.config.input
    if source == "summary":
        from ..features.summary import summary_vectors

        x = torch.from_numpy(summary_vectors(trajs, encoder.kinematics))
    else:
        x = torch.from_numpy(encoder.embed_actions(trajs, output=source))
    with torch.no_grad():
        tok = projector(x)
    return {"input": source, "norm": [round(float(v), 4) for v in tok.norm(dim=1)],
            "first": [[round(float(v), 5) for v in row[:8]] for row in tok]}
