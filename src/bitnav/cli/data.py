"""``bitnav data ...``: build, check and draw the contrastive trajectory groups."""

from __future__ import annotations

import json
import sys
import time

from ..data.augment import AugmentConfig
from ..data.check import check_follower
from ..data.follower import POLICIES, TRAIN_EXECUTIONS, FollowerConfig
from ..data.groups import build_groups, manifest_header, manifest_path, read_groups, write_groups
from ..data.plot import plot_group
from ..data.procedural import ProceduralConfig, evaluation_trajectories, r2r_like_sources
from ..data.sources import SOURCES, vlnce_sources
from ..errors import InputError
from ..features.actions import Kinematics
from ..io import atomic_path, check_output_path
from .common import (
    add_vlnce_arg,
    finite_positive_float,
    group_size,
    nonnegative_float,
    nonnegative_int,
    positive_int,
    print_json,
    print_table,
    probability,
)


def register(sub) -> None:
    p = sub.add_parser("data", help="build, check and draw trajectory groups",
                       description="Data stage (paper Sec. III-A/B): VLN-CE episodes to contrastive groups.")
    dsub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)

    b = dsub.add_parser("build", help="build augmented groups into a Parquet file",
                        description="One group per path (trajectory_id): the source trajectory plus "
                                    "endpoint-preserving variants. Writes FILE.parquet and "
                                    "FILE.parquet.manifest.json (counts, parameters, action mix, hash).")
    add_vlnce_arg(b)
    b.add_argument("--split", default="train", help="VLN-CE split (default: train)")
    b.add_argument("--source", choices=SOURCES, default="auto",
                   help="gt: official actions; reference: waypoint follower on reference_path; "
                        "auto: gt where the split has a gt file (default)")
    b.add_argument("--procedural", type=positive_int, metavar="N", default=None,
                   help="instead of VLN-CE, build N groups from procedural R2R-like paths")
    b.add_argument("--out", required=True, metavar="FILE.parquet", help="output group file")
    b.add_argument("--variants", type=group_size, default=10, help="trajectories per group, at least 2 (default 10)")
    b.add_argument("--seed", type=nonnegative_int, default=0, help="augmentation seed (default 0)")
    b.add_argument("--max-length-ratio", type=finite_positive_float, default=AugmentConfig.max_length_ratio,
                   help="variant length cap relative to its source (default %(default)s)")
    b.add_argument("--max-length", type=positive_int, default=AugmentConfig.max_length,
                   help="absolute variant length cap (default %(default)s)")
    b.add_argument("--free-end-heading", action="store_true",
                   help="do not re-aim variants to the source's final heading")
    b.add_argument("--executions", nargs="*", metavar="POLICY", default=None,
                   help="add each path's real executions by these follower settings to its group "
                        "(POLICY[-DEGREES][-wrRADIUS], e.g. threshold-10 greedy-wr0.75; with no names: "
                        f"{' '.join(TRAIN_EXECUTIONS)}); distinct ones only, the rest of the group augmented")
    b.add_argument("--max-executions", type=positive_int, default=6,
                   help="at most this many real executions per group (default %(default)s)")
    b.add_argument("--max-execution-ratio", type=finite_positive_float, default=1.3,
                   help="drop executions longer than this times the source (default %(default)s)")
    b.add_argument("--same-end-heading", action="store_true",
                   help="turn each real execution on the spot at its end to face the way the source ends "
                        "(they end one turn apart about half the time), so a group shares its end pose")
    b.add_argument("--json", action="store_true", help="print the manifest as JSON")
    b.set_defaults(func=cmd_build)

    c = dsub.add_parser("check-follower", help="compare follower actions with official gt actions",
                        description="Runs the waypoint follower on every path of a split that has gt "
                                    "actions and reports length ratio, end-position difference, "
                                    "normalised edit distance and turn ratio.")
    add_vlnce_arg(c)
    c.add_argument("--split", default="val_unseen")
    c.add_argument("--policy", choices=POLICIES, default=FollowerConfig.policy)
    c.add_argument("--turn-threshold", type=finite_positive_float, default=FollowerConfig.turn_threshold_deg,
                   help="threshold policy: re-aim above this heading error, degrees")
    c.add_argument("--primitive-cost", type=nonnegative_float, default=FollowerConfig.primitive_cost,
                   help="greedy policy: cost per action of a primitive")
    c.add_argument("--waypoint-radius", type=finite_positive_float, default=FollowerConfig.waypoint_radius,
                   help="an intermediate waypoint is reached within this many metres")
    c.add_argument("--goal-radius", type=finite_positive_float, default=FollowerConfig.goal_radius,
                   help="stop within this many metres of the last waypoint")
    c.add_argument("--json", action="store_true", help="print JSON")
    c.set_defaults(func=cmd_check)

    s = dsub.add_parser("show", help="draw one group's variants as a PNG",
                        description="Plots every trajectory of a group in the start's local frame, "
                                    "start and end marked.")
    s.add_argument("file", help="group file (.parquet)")
    s.add_argument("--group", type=nonnegative_int, default=0, help="group id (default 0)")
    s.add_argument("--out", required=True, help="output PNG")
    s.set_defaults(func=cmd_show)

    g = dsub.add_parser("eval-set", help="write the Sec. IV-C evaluation trajectories as JSON lines",
                        description="Random trajectories of every length from --min-length to "
                                    "--max-length, --per-length of each, fixed seed; each step is "
                                    "forward, turn-left or turn-right with the given probabilities.")
    g.add_argument("--out", required=True, help="output .jsonl (one {\"actions\": [...]} per line)")
    g.add_argument("--min-length", type=positive_int, default=20)
    g.add_argument("--max-length", type=positive_int, default=124)
    g.add_argument("--per-length", type=positive_int, default=10)
    g.add_argument("--seed", type=nonnegative_int, default=0)
    g.add_argument("--probs", type=probability, nargs=3, default=[1 / 3, 1 / 3, 1 / 3],
                   metavar=("FWD", "LEFT", "RIGHT"))
    g.set_defaults(func=cmd_eval_set)


def _follower(args) -> FollowerConfig:
    return FollowerConfig(policy=args.policy, turn_threshold_deg=args.turn_threshold,
                          primitive_cost=args.primitive_cost, waypoint_radius=args.waypoint_radius,
                          goal_radius=args.goal_radius)


def cmd_build(args) -> dict:
    t0 = time.perf_counter()
    check_output_path(args.out, "--out")  # both files, before minutes of work
    check_output_path(manifest_path(args.out), "the manifest beside --out")
    aug = AugmentConfig(variants=args.variants, max_length_ratio=args.max_length_ratio,
                        max_length=args.max_length, keep_end_heading=not args.free_end_heading)
    follower = FollowerConfig()
    if args.same_end_heading and args.executions is None:
        raise InputError("--same-end-heading aligns the real executions of --executions; give --executions too")
    if args.procedural and args.executions is not None:
        raise InputError("--executions runs the follower on real R2R paths; procedural groups (--procedural) have "
                         "none: give one or the other")
    if args.procedural:
        sources = r2r_like_sources(args.procedural, seed=args.seed, follower=follower)
        header = manifest_header(None, "procedural", args.seed, aug, follower,
                                 {"procedural": ProceduralConfig().to_dict(), "paths": args.procedural})
    else:
        executions = () if args.executions is None else (tuple(args.executions) or TRAIN_EXECUTIONS)
        sources, used, inputs = vlnce_sources(args.vlnce, args.split, args.source, follower, executions=executions,
                                              max_executions=args.max_executions,
                                              max_execution_ratio=args.max_execution_ratio,
                                              same_end_heading=args.same_end_heading)
        inputs = {**inputs, "executions": list(executions), "max_executions": args.max_executions,
                  "max_execution_ratio": args.max_execution_ratio, "same_end_heading": args.same_end_heading}
        header = manifest_header(args.split, used, args.seed, aug, follower if used == "reference" else None, inputs)
    table, stats = build_groups(sources, aug, seed=args.seed, progress=sys.stderr.isatty(),  # no bars in logs
                                kin=Kinematics(follower.step_length, follower.turn_angle_deg))
    manifest = write_groups(args.out, table, {**header, "counts": stats,
                                              "build_seconds": round(time.perf_counter() - t0, 2)})
    if args.json:
        print_json(manifest)
    else:
        s, v = stats["sources"], stats["variants"]
        print_table([
            ("output", args.out), ("source", header["source"]), ("groups", stats["groups"]),
            ("trajectories", stats["trajectories"]), ("dropped sources", stats["dropped_sources"]),
            *((f"members: {k}", v) for k, v in stats["members_by_origin"].items()),
            ("source length", f"{s['mean_length']:.1f} +- {s['std_length']:.1f}"),
            ("variant length", f"{v['mean_length']:.1f} +- {v['std_length']:.1f}"),
            ("source forward share", s["action_share"]["forward"]),
            ("variant forward share", v["action_share"]["forward"]),
            ("seconds", manifest["build_seconds"]),
        ], title="groups built")
    return manifest


def cmd_check(args) -> dict:
    result = check_follower(args.vlnce, args.split, _follower(args))
    if args.json:
        print_json(result)
    else:
        print_table([(k, v) for k, v in result.items() if k != "follower"],
                    title=f"follower ({args.policy}) against official actions")
    return result


def cmd_show(args) -> dict:
    check_output_path(args.out, "--out")
    table = read_groups(args.file)
    result = plot_group(table, args.group, args.out)
    print(f"wrote {args.out}: group {args.group}, {len(result['variants'])} trajectories")
    return result


def cmd_eval_set(args) -> dict:
    check_output_path(args.out, "--out")
    trajs = evaluation_trajectories(args.min_length, args.max_length, args.per_length, args.seed, args.probs)
    with atomic_path(args.out) as tmp:
        with open(tmp, "w") as f:
            for a in trajs:
                f.write(json.dumps({"actions": a.tolist()}) + "\n")
    print(f"wrote {args.out}: {len(trajs)} trajectories")
    return {"out": args.out, "trajectories": len(trajs)}
