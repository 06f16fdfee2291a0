"""``bitnav align``: train the projector between a frozen encoder and a frozen LM."""

from __future__ import annotations

from ..bridge.projector import PROJECTOR_INPUTS
from ..errors import InputError
from ..queries import QUERIES
from ..training.config import load_yaml
from .common import (
    add_device_arg,
    finite_positive_float,
    nonnegative_float,
    nonnegative_int,
    positive_int,
    print_table,
    probability,
    stored_config,
)

_FLAGS = ("steps", "batch_size", "lr", "seed", "threads", "random_trajectories", "val_trajectories",
          "val_every", "checkpoint_every", "warmup_steps", "class_balance", "select_metric", "aux_weight", "aux_batch",
          "device")


def register(sub) -> None:
    p = sub.add_parser(
        "align", help="train the projector (encoder and language model stay frozen)",
        description="Trains the projector of Eq. (16) on questions with exact answers (loss on the answer "
                    "tokens). The run folder gets config.json, metrics.jsonl, resumable checkpoints/ and best/.")
    p.add_argument("--checkpoint", metavar="DIR", help="frozen encoder: run or saved encoder folder")
    p.add_argument("--lm", help="smollm2 (default), qwen3-vl:PATH or hf:PATH")
    p.add_argument("--out", help="run folder (default runs/align)")
    p.add_argument("--projector-input", choices=PROJECTOR_INPUTS, metavar="IN",
                   help="what it reads: " + ", ".join(PROJECTOR_INPUTS))
    p.add_argument("--queries", nargs="+", choices=list(QUERIES), metavar="QUERY",
                   help="queries to train on (default: all eleven)")
    p.add_argument("--query-weights", nargs="+", metavar="Q=W", type=_query_weight,
                   help="relative chance of a query (others 1): q1=3 q2=3")
    p.add_argument("--boundary-weights", nargs="+", metavar="Q=W", type=_query_weight,
                   help="near-tie items drawn W x as often in their class")
    p.add_argument("--source-classes", nargs="+", choices=list(QUERIES), metavar="QUERY",
                   help="draw these queries' answers per source (random, R2R)")
    p.add_argument("--init-from", metavar="DIR", help="a projector to start from (another encoder's too)")
    p.add_argument("--train-groups", metavar="FILE", help="R2R groups whose trajectories join the pool")
    p.add_argument("--config", metavar="YAML", help="options from a YAML file (AlignConfig fields)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue it (--steps, --threads, ... may change)")
    p.add_argument("--force", action="store_true", help="clear --out if it holds another run")
    p.add_argument("--steps", type=positive_int, metavar="N")
    p.add_argument("--batch-size", type=positive_int, metavar="N")
    p.add_argument("--lr", type=finite_positive_float)
    p.add_argument("--warmup-steps", type=nonnegative_int, metavar="N")
    p.add_argument("--seed", type=nonnegative_int, metavar="N")
    p.add_argument("--threads", type=positive_int, metavar="N")
    p.add_argument("--random-trajectories", type=nonnegative_int, metavar="N")
    p.add_argument("--val-trajectories", type=nonnegative_int, metavar="N")
    p.add_argument("--class-balance", type=probability, metavar="B",
                   help="classes drawn with p ~ frequency**B (default 0.5)")
    p.add_argument("--aux-weight", type=nonnegative_float, metavar="W",
                   help="weight of linear answer heads on the token (default 0)")
    p.add_argument("--aux-batch", type=positive_int, metavar="N", help="their trajectories a step (256)")
    p.add_argument("--aux-heading", action="store_true", help="and a head for the 24 headings")
    p.add_argument("--motion-noise", nargs="+", metavar="P",
                   help="robot presets: noisy executions join the pool")
    p.add_argument("--select-metric", choices=("mean", "balanced_mean"), metavar="M",
                   help="mean (default) or balanced_mean: picks best/")
    p.add_argument("--val-every", type=positive_int, metavar="N")
    p.add_argument("--checkpoint-every", type=positive_int, metavar="N")
    p.add_argument("--fp32", action="store_true", help="no bfloat16 autocast")
    p.add_argument("--no-prefix-cache", action="store_true",
                   help="recompute the chat header each step (timing)")
    add_device_arg(p)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_align)


def _query_weight(text: str) -> tuple[str, float]:
    import argparse

    q, sep, w = text.partition("=")
    try:
        if not sep or q not in QUERIES:
            raise ValueError
        return q, nonnegative_float(w)
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(f"{text!r} is not QUERY=WEIGHT with a known query and a weight >= 0") from None


def cmd_align(args) -> dict:
    from ..training.align import RESUMABLE, AlignConfig, align

    given = {k: getattr(args, k) for k in _FLAGS if getattr(args, k) is not None}
    if args.fp32:
        given["bf16"] = False
    if args.aux_heading:
        given["aux_heading"] = True
    if args.no_prefix_cache:
        given["prefix_cache"] = False
    if args.no_progress:
        given["progress"] = False
    if args.resume:
        d = stored_config(args.resume, "align", given, RESUMABLE,
                          bool(args.checkpoint or args.lm or args.config or args.force or args.init_from
                               or args.query_weights or args.boundary_weights or args.source_classes
                               or args.motion_noise))
        cfg, resume = AlignConfig.from_dict(d), True
    else:
        d = load_yaml(args.config) if args.config else {}
        for k, attr in (("checkpoint", "checkpoint"), ("lm", "lm"), ("out", "out"),
                        ("projector_input", "projector_input"), ("queries", "queries"),
                        ("train_groups", "train_groups"), ("init_from", "init_from"),
                        ("source_classes", "source_classes"), ("motion_noise", "motion_noise")):
            if getattr(args, attr):
                d[k] = getattr(args, attr)
        if args.query_weights:
            d["query_weights"] = dict(args.query_weights)
        if args.boundary_weights:
            d["boundary_weights"] = dict(args.boundary_weights)
        d.update(given)
        if not d.get("checkpoint"):
            raise InputError("--checkpoint is required (the trained encoder)")
        cfg, resume = AlignConfig.from_dict(d), False
    summary = align(cfg, resume=resume, force=args.force)
    best = summary.get("best") or {}
    print_table([("run", summary["run"]), ("steps", summary["global_step"]),
                 ("train seconds", summary["train_seconds"]),
                 ("projector parameters", summary["projector_parameters"])] +
                [(f"val {k}", v) for k, v in best.items()], title="alignment finished")
    return summary
