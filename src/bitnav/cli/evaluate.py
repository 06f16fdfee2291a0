"""``bitnav eval ...`` and ``bitnav embed``: evaluation of a trained encoder."""

from __future__ import annotations

import sys

import numpy as np

from ..data.follower import CROSS_SOURCE_POLICIES
from ..data.groups import load_manifest, read_groups
from ..data.robot import PRESETS as ROBOT_PRESETS
from ..data.trajectories import read_trajectories
from ..errors import InputError
from ..io import atomic_path, write_json, write_text
from ..models.device import resolve_device
from ..models.encoder import TrajectoryEncoder, resolve_checkpoint
from ..queries import QUERIES
from .common import add_device_arg, add_vlnce_arg, check_writable, nonnegative_float, nonnegative_int, positive_int

LONG_TRAJECTORY = 10_000  # steps; a longer trajectory gets a line saying what is coming


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate an encoder: retrieval, probes, trajectory QA",
                       description="Evaluation stage (paper Sec. IV).")
    esub = p.add_subparsers(dest="eval_command", metavar="SUBCOMMAND", required=True)
    r = esub.add_parser("retrieval", help="Recall@K / MAP@R over a group file, beside the end-pose baseline",
                        description="Exact cosine nearest neighbours over the whole pool (the query "
                                    "excluded). recall@K divides by min(K, positives); recall@K_paper is "
                                    "Eq. (18) literally (divided by 9 whatever K, so recall@1_paper <= 1/9). "
                                    "Also: hit@K, precision@1, map@r, the test InfoNCE loss, and the same "
                                    "figures for nearest neighbours on the dead-reckoned end pose.")
    r.add_argument("--checkpoint", required=True, help="run folder or saved encoder folder")
    r.add_argument("--data", required=True, help="group file (.parquet)")
    r.add_argument("--json", metavar="OUT.json", help="write the results here")
    r.add_argument("--groups-per-batch", type=positive_int, default=6, help="batch shape of the test loss")
    r.add_argument("--max-groups", type=positive_int, default=None, help="evaluate the first N groups only")
    add_device_arg(r)
    r.set_defaults(func=cmd_retrieval)

    x = esub.add_parser("cross-source", help="real follower executions against the official actions",
                        description="Queries: each path's execution by the waypoint follower under one "
                                    "setting (one query set per --policies name); gallery: the official gt "
                                    "actions of every path of the split. Reports top-1, top-5, mean rank and "
                                    "MAP for z, hidden and pooled of each checkpoint, beside nearest "
                                    "neighbours on the dead-reckoned end pose and on the arc-length "
                                    "resampled path, on the same queries.")
    add_vlnce_arg(x)
    x.add_argument("--checkpoint", nargs="+", required=True, help="one or more encoder folders")
    x.add_argument("--split", default="val_unseen", help="a split with gt actions (default val_unseen)")
    x.add_argument("--policies", nargs="+", default=list(CROSS_SOURCE_POLICIES), metavar="POLICY",
                   help="follower settings, POLICY[-DEGREES][-wrRADIUS] (default: %(default)s; "
                        "threshold-15 and greedy-wr0.4 are in no training group)")
    x.add_argument("--outputs", nargs="+", default=["z", "hidden", "pooled"], choices=("z", "hidden", "pooled"))
    x.add_argument("--json", metavar="OUT.json", help="write the results here")
    add_device_arg(x)
    x.set_defaults(func=cmd_cross_source)

    rb = esub.add_parser("robustness", help="the memory on measured, noisy poses (a robot's motion model)",
                         description="Each path's follower commands are executed by a motion model "
                                     "(bitnav.data.robot: actuation noise, collisions, odometry drift); the "
                                     "memory reads the measured poses. Cross-source top-1 against the gt "
                                     "actions on the lattice, beside the memory on the commands and two "
                                     "oracles: the end pose from the odometry, and from the commands. "
                                     "Writes the JSON, a Markdown table and a figure beside it.")
    add_vlnce_arg(rb)
    rb.add_argument("--checkpoint", nargs="+", metavar="DIR",
                    help="encoder folders, compared side by side (default: the shipped default)")
    rb.add_argument("--split", default="val_unseen", help="a split with gt actions (default val_unseen)")
    rb.add_argument("--presets", nargs="+", metavar="MODEL", default=list(ROBOT_PRESETS),
                    help=f"motion models (default: all of {', '.join(ROBOT_PRESETS)})")
    rb.add_argument("--levels", nargs="+", type=nonnegative_float, default=[1.0], metavar="X",
                    help="each preset's noise times X (default 1)")
    rb.add_argument("--seed", type=nonnegative_int, default=0, metavar="N")
    rb.add_argument("--max-paths", type=positive_int, metavar="N", help="the first N paths only")
    rb.add_argument("--qa", nargs="+", metavar="QUERY", choices=list(QUERIES),
                    help="also ask these queries along the paths, through a pair (see --projector)")
    rb.add_argument("--qa-paths", type=positive_int, default=60, metavar="N", help="paths asked (default 60)")
    rb.add_argument("--every", type=positive_int, default=10, metavar="N", help="ask every N steps (default 10)")
    rb.add_argument("--projector", help="the QA pair's projector (default: the shipped projector aligned to the "
                                        "first --checkpoint)")
    rb.add_argument("--json", required=True, metavar="OUT.json")
    add_device_arg(rb)
    rb.add_argument("--no-progress", action="store_true")
    rb.set_defaults(func=cmd_robustness)

    rs = esub.add_parser("resolution", help="embedding distance against end distance for pairs of real paths",
                         description="For every pair of paths of the split (official actions), the distance "
                                     "between their dead-reckoned end positions against the cosine distance of "
                                     "their embeddings, beside the distance between two real executions of the "
                                     "same path (follower vs official). Writes a PNG and the numbers as JSON.")
    add_vlnce_arg(rs)
    rs.add_argument("--checkpoint", nargs="+", required=True, help="one or more encoder folders")
    rs.add_argument("--split", default="val_unseen", help="a split with gt actions (default val_unseen)")
    rs.add_argument("--policy", default="greedy", help="the follower setting of the second execution")
    rs.add_argument("--output", choices=("z", "hidden", "pooled"), default="z")
    rs.add_argument("--out", required=True, metavar="OUT.png", help="the figure; OUT.json beside it")
    add_device_arg(rs)
    rs.set_defaults(func=cmd_resolution)

    pr = esub.add_parser("probe", help="linear probes for Q1/Q2 on z and on the pooled vector",
                         description="Logistic regression fitted on held-out random trajectories reads "
                                     "the paper's queries (Q1 final heading, Q2 most frequent action) from "
                                     "the frozen embedding z and from the pooled vector h-bar; scored on the "
                                     "Sec. IV-C evaluation set.")
    pr.add_argument("--checkpoint", required=True)
    pr.add_argument("--queries", nargs="+", default=["q1", "q2"], choices=list(QUERIES))
    pr.add_argument("--n-train", type=positive_int, default=4000)
    pr.add_argument("--balanced", action="store_true",
                    help="weigh training classes by inverse frequency (reads rare answers as well as z allows)")
    pr.add_argument("--json", metavar="OUT.json")
    add_device_arg(pr)
    pr.set_defaults(func=cmd_probe)

    c = esub.add_parser("curve", help="plot a run's training curve",
                        description="Train loss by step, and validation loss and a metric by step, from the "
                                    "run folder's metrics.jsonl, as a PNG.")
    c.add_argument("run", help="training or alignment run folder")
    c.add_argument("--out", required=True, help="output PNG")
    c.add_argument("--metric", default="recall@9",
                   help="validation metric(s) to draw, comma separated (default recall@9; alignment runs: q1,q2,mean)")
    c.set_defaults(func=cmd_curve)

    import importlib.util

    if importlib.util.find_spec("bitnav.cli.qa") is not None:
        from . import qa
        qa.register(esub)
    from . import navigate

    navigate.register_eval(esub)
    navigate.register_report(esub)

    e = sub.add_parser("embed", help="embed trajectories with a trained encoder",
                       description="Writes one L2-normalised embedding per trajectory, in input order, as "
                                   "a float32 .npy array. Input: a group file (.parquet) or JSON lines with "
                                   "an 'actions' list per line.")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--trajectories", required=True, help=".parquet group file or .jsonl")
    e.add_argument("--out", required=True, help="output .npy")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.add_argument("--output", choices=("z", "hidden", "pooled"), default="z",
                   help="z: the embedding (default); hidden: the head's 256-D layer; pooled: h-bar")
    add_device_arg(e)
    e.set_defaults(func=cmd_embed)



def _encoder(checkpoint, device: str | None) -> TrajectoryEncoder:
    """A saved encoder on ``--device`` (checked first: a bad name is one line, before any load)."""
    where = resolve_device(device)
    return TrajectoryEncoder.from_pretrained(checkpoint).to(where)


def cmd_retrieval(args) -> dict:
    from ..evaluation.encoder_eval import end_pose_baseline, evaluate_encoder

    if args.json:
        check_writable(args.json, "--json")  # before the work, not after it
    model = _encoder(args.checkpoint, args.device)
    table = read_groups(args.data)
    manifest = load_manifest(args.data) or {}  # a broken or foreign manifest is refused before the work
    if args.max_groups:
        table = table.subset(np.flatnonzero(np.isin(table.group_id, np.unique(table.group_id)[:args.max_groups])))
    try:
        bite = evaluate_encoder(model, table, groups_per_batch=args.groups_per_batch)
        base = end_pose_baseline(table)
    except InputError as e:  # the pool's problem is the file's: name it
        raise InputError(f"{args.data}: {e}") from None
    result = {"checkpoint": str(resolve_checkpoint(args.checkpoint)), "data": str(args.data),
              "data_manifest_sha256": manifest.get("content_sha256"),
              "encoder": model.config.to_dict(), **bite, "end_pose_baseline": base}
    keys = ["recall@1", "recall@5", "recall@9", "recall@1_paper", "recall@5_paper", "recall@9_paper",
            "hit@1", "hit@5", "hit@9", "precision@1", "map@r"]
    print(f"retrieval over {bite['pool']} trajectories ({len(np.unique(table.group_id))} groups)")
    print(f"  {'metric':<16}{'encoder':>10}{'end pose':>10}")
    for k in keys:
        print(f"  {k:<16}{bite[k]:>10.4f}{base[k]:>10.4f}")
    print(f"  {'infonce':<16}{bite['infonce']:>10.4f}")
    if args.json:
        write_json(args.json, result)
    return result


def cmd_cross_source(args) -> dict:
    from ..evaluation.cross_source import cross_source_benchmark, real_executions

    if args.json:
        check_writable(args.json, "--json")
    encoders = _named_encoders(args.checkpoint, args.device)
    execs = real_executions(args.vlnce, args.split, args.policies)
    res = cross_source_benchmark(encoders, execs, args.outputs)
    result = {"split": args.split, "checkpoints": {n: str(resolve_checkpoint(c)) for n, c in zip(encoders, args.checkpoint)},
              **res}
    print(cross_source_table(res))
    if args.json:
        write_json(args.json, result)
    return result


def _qa_projector(given: str | None, checkpoint: str) -> str:
    """The projector of the QA pair: ``given``, else the shipped projector aligned to
    ``checkpoint`` (the first --checkpoint), so that the questions read the encoder compared."""
    from ..bridge.pairing import projector_encoder
    from ..models.api import shipped_model

    if given:
        return given
    want = resolve_checkpoint(checkpoint).resolve()
    for key in ("projector", "robot_projector"):
        if projector_encoder(shipped_model(key)).resolve() == want:
            return str(shipped_model(key))
    raise InputError(f"--qa: no shipped projector is aligned to {checkpoint}; give --projector")


def cmd_robustness(args) -> dict:
    from pathlib import Path

    from ..bridge.backends import bf16_is_native
    from ..data.robot import get_model, scaled
    from ..evaluation.cross_source import real_executions
    from ..evaluation.robustness import plot_robustness, robustness, robustness_table
    from ..models.api import shipped_model

    out = Path(args.json)
    md, png = out.with_suffix(".md"), out.with_name(out.stem + "_top1.png")
    for path in (out, md, png):
        check_writable(path, "--json" if path == out else "a file beside --json")
    for name in args.presets:
        for level in args.levels:
            scaled(get_model(name), level)  # an unknown preset, or one that cannot scale that far, fails before any work
    checkpoints = args.checkpoint or [str(shipped_model("default"))]
    projector = _qa_projector(args.projector, checkpoints[0]) if args.qa else None  # before any work
    encoders = _named_encoders(checkpoints, args.device)
    names = list(encoders)
    execs = real_executions(args.vlnce, args.split, ["greedy"], progress=not args.no_progress,
                            max_paths=args.max_paths)
    res = robustness(encoders, execs["queries"]["greedy"], execs["gt"], args.presets, args.levels, args.seed)
    res.update(split=args.split, checkpoint=_shown(resolve_checkpoint(checkpoints[0])), encoder=names[0],
               checkpoints=[_shown(resolve_checkpoint(c)) for c in checkpoints], encoders=names)
    table = robustness_table(res, names)
    if args.qa:
        from ..bridge.alignment import TrajectoryLM
        from ..evaluation.robustness import robustness_qa, robustness_qa_table

        tlm = TrajectoryLM.from_pretrained(projector, device=args.device)
        res["qa_projector"] = _shown(Path(projector))
        res["qa"] = robustness_qa(tlm, execs["queries"]["greedy"][:args.qa_paths], args.presets, args.qa,
                                  args.every, args.seed, progress=not args.no_progress,
                                  bf16=bf16_is_native(tlm.device.type))
        table += "\n" + robustness_qa_table(res["qa"])
    write_json(out, res)
    write_text(md, table)
    plot_robustness(res, names, png)
    print(table, end="")
    print(f"wrote {out}, {md} and {png}")
    return res


def _shown(path) -> str:
    """A path as the results record it: relative to the working folder when inside it."""
    import os

    rel = os.path.relpath(path)
    return rel if not rel.startswith("..") else str(path)


def _named_encoders(checkpoints, device: str | None = None) -> dict:
    """name -> encoder, named by folder (a run folder by its own name, not ``best``)."""
    encoders = {}
    for ck in checkpoints:
        folder = resolve_checkpoint(ck)
        name = folder.parent.name if folder.name == "best" else folder.name
        encoders[name if name not in encoders else str(ck)] = _encoder(ck, device)
    return encoders


def cmd_resolution(args) -> dict:
    from pathlib import Path

    from ..evaluation.cross_source import real_executions
    from ..evaluation.resolution import plot_resolution, resolution

    if Path(args.out).suffix.lower() != ".png":
        raise InputError(f"--out {args.out}: give the figure's .png path (the JSON is written beside it)")
    check_writable(args.out, "--out")
    json_out = Path(args.out).with_suffix(".json")
    check_writable(json_out, "the JSON beside --out")
    encoders = _named_encoders(args.checkpoint, args.device)
    execs = real_executions(args.vlnce, args.split, [args.policy])
    res = {n: resolution(m, execs["gt"], execs["queries"][args.policy], args.output) for n, m in encoders.items()}
    plot_resolution(res, args.out, f"{args.split}: {res[next(iter(res))]['paths']} paths, second execution: "
                                   f"follower {args.policy}")
    write_json(json_out, {"split": args.split, "policy": args.policy, "results": res})
    for n, r in res.items():
        print(f"{n}: resolution {r['resolution_m']} m; same path p50/p95 {r['same_path_p50']:.4f}/"
              f"{r['same_path_p95']:.4f}; confusable pairs (end > 0.5 m apart) {r['confusable_pairs']}")
    print(f"wrote {args.out} and {json_out}")
    return res


def cross_source_table(res: dict) -> str:
    """Top-1 / top-5 / mean rank of every method, a row per method, a column block per policy."""
    lines = [f"cross-source retrieval over {res['paths']} paths (query: follower execution; gallery: gt)"]
    for policy, row in res["policies"].items():
        ex = row["execution"]
        lines.append(f"  {policy}  (end diff {ex['median_end_diff_m']:.3f} m median, identical to gt "
                     f"{ex['identical_to_gt']:.3f})")
        lines.append(f"    {'method':<28}{'top-1':>8}{'top-5':>8}{'mean rank':>11}{'MAP':>8}")
        for k, m in row.items():
            if k != "execution":
                lines.append(f"    {k:<28}{m['top1']:>8.4f}{m['top5']:>8.4f}{m['mean_rank']:>11.2f}{m['map']:>8.4f}")
    return "\n".join(lines)


def cmd_probe(args) -> dict:
    from ..evaluation.probes import linear_probe

    if args.json:
        check_writable(args.json, "--json")
    model = _encoder(args.checkpoint, args.device)
    result = {"checkpoint": str(resolve_checkpoint(args.checkpoint)),
              **linear_probe(model, tuple(args.queries), n_train=args.n_train,
                             class_weight="balanced" if args.balanced else None)}
    print(f"linear probe accuracy (train {result['n_train']}, test {result['n_test']}"
          f"{', balanced class weights' if args.balanced else ''})")
    print(f"  {'query':<12}{'answer':<12}{'n':>6}{'z':>8}{'pooled':>8}{'majority':>10}")
    for q in args.queries:
        print(f"  {q:<12}{'all':<12}{result['n_test']:>6}{result['z'][q]:>8.3f}{result['pooled'][q]:>8.3f}"
              f"{result['majority'][q]:>10.3f}")
        for a, v in result["per_class"]["z"][q].items():
            print(f"  {'':<12}{a:<12}{v['n']:>6}{v['accuracy']:>8.3f}"
                  f"{result['per_class']['pooled'][q][a]['accuracy']:>8.3f}")
        print(f"  {'':<12}{'balanced':<12}{'':>6}{result['balanced']['z'][q]:>8.3f}{result['balanced']['pooled'][q]:>8.3f}")
    if args.json:
        write_json(args.json, result)
    return result


def cmd_curve(args) -> dict:
    from ..evaluation.curves import plot_curve

    check_writable(args.out, "--out")
    res = plot_curve(args.run, args.out, args.metric)
    print(f"wrote {args.out}: {res['train_rows']} train rows, {res['val_rows']} validation rows")
    return res


def cmd_embed(args) -> dict:
    check_writable(args.out, "--out")
    model = _encoder(args.checkpoint, args.device)
    trajs = read_trajectories(args.trajectories)
    steps, longest = sum(len(t) for t in trajs), max((len(t) for t in trajs), default=0)
    if longest > LONG_TRAJECTORY:  # say what is coming: one pass over the longest, no finer progress
        print(f"embedding {len(trajs)} trajector{'y' if len(trajs) == 1 else 'ies'}, {steps:,} steps in all, the longest {longest:,}: the "
              "progress bar moves a batch (up to 512 trajectories) at a time", file=sys.stderr)
    emb = model.embed_actions(trajs, output=args.output, progress=not args.no_progress)
    with atomic_path(args.out) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, emb)
    print(f"wrote {args.out}: {emb.shape[0]} x {emb.shape[1]} ({args.output})")
    return {"out": args.out, "shape": list(emb.shape)}
