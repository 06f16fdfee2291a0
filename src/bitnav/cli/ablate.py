"""``bitnav ablate``: the feature-set x architecture grid."""

from __future__ import annotations

from ..errors import InputError
from ..models.config import ARCHS
from .common import add_vlnce_arg, check_run_folder, nonnegative_int, positive_int, probability


def register(sub) -> None:
    p = sub.add_parser(
        "ablate", help="train and compare the feature-set x architecture grid",
        description="Trains every cell of {2d,3d,5d,7d} x {bigru,gru,lstm,transformer} with the same "
                    "optimiser, batches and step budget, evaluates each on the same validation groups, "
                    "and writes ablation.json, ablation.md, arch_loss.png (Fig. 3) and "
                    "feature_recall.png (Fig. 5). Finished cells are kept, so an interrupted grid resumes. "
                    "Default budget (fits 2 CPU cores, about 1 minute a cell): 300 steps of 6 groups, "
                    "validation on the first 300 groups.")
    p.add_argument("--grid", choices=("arch", "recipe"), default="arch",
                   help="arch: feature set x architecture (default); recipe: random or hard-negative batches x "
                        "augmented groups or groups with real follower executions (needs --exec-data), scored "
                        "within-group and on the cross-source benchmark, for one --archs architecture")
    p.add_argument("--report", action="store_true",
                   help="draw ablation.json, ablation.md and the figures from the cells --out holds; train nothing")
    p.add_argument("--costs", action="store_true",
                   help="with --report: also time the streaming memory of each architecture's first cell "
                        "(a one-thread benchmark of about a minute; run it on an idle machine)")
    p.add_argument("--data", help="training group file")
    p.add_argument("--exec-data", help="recipe grid: group file built with `bitnav data build --executions`")
    p.add_argument("--hard-ratio", type=probability, default=0.5, help="recipe grid: share of hard batches (default 0.5)")
    add_vlnce_arg(p)
    p.add_argument("--val", help="validation group file")
    p.add_argument("--out", default="runs/ablate", help="ablation folder (default runs/ablate)")
    p.add_argument("--features", nargs="+", default=["2d", "3d", "5d", "7d"], choices=["2d", "3d", "5d", "7d"])
    p.add_argument("--archs", nargs="+", default=list(ARCHS), choices=list(ARCHS))
    p.add_argument("--seeds", nargs="+", type=nonnegative_int, metavar="N",
                   help="train each cell with each seed (folders ARCH_FEATURES_sN; default: the config's seed)")
    p.add_argument("--steps", type=positive_int, default=300,
                   help="optimiser steps per cell at most (default 300; with patience in --config a cell stops "
                        "once validation Recall@9 has stopped rising)")
    p.add_argument("--val-max-groups", type=nonnegative_int, default=300, help="validation groups (0: all; default 300)")
    p.add_argument("--config", metavar="YAML", help="base training options (TrainConfig fields)")
    p.add_argument("--threads", type=positive_int)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_ablate)


def cmd_ablate(args) -> dict:
    from ..training.ablation import grid_base_config, grid_report, markdown_table, run_grid

    check_run_folder(args.out, "ablation folder")
    if args.report:
        result = grid_report(args.out, costs=_costs(args.out) if args.costs else None)
        print(markdown_table(result["cells"]))
        print(f"wrote {args.out}/ablation.json, ablation.md, arch_loss.png, feature_recall.png, curves.png")
        return result
    if not (args.data and args.val):
        raise InputError("--data and --val are required to train a grid (--report only draws one)")
    base = grid_base_config(args.data, args.val, args.steps, args.val_max_groups or None, args.config, args.threads,
                            progress=not args.no_progress)
    if args.grid == "recipe":
        from ..training.recipes import recipes_table, run_recipe_ablation

        if len(args.archs) != 1:
            raise InputError("--grid recipe trains one architecture: give exactly one --archs")
        result = run_recipe_ablation(base, args.archs[0], args.data, args.exec_data, args.hard_ratio, args.out,
                                     args.vlnce)
        print(recipes_table(result))
        print(f"wrote {args.out}/recipes.json, recipes.md, recipes.png")
        return result
    result = run_grid(base, args.out, tuple(args.features), tuple(args.archs), seeds=tuple(args.seeds or [None]))
    print(markdown_table(result["cells"]))
    print(f"wrote {args.out}/ablation.json, ablation.md, arch_loss.png, feature_recall.png, curves.png")
    return result


def _costs(out: str) -> dict:
    """:func:`~bitnav.bench.streaming.memory_costs` of the best encoder of each architecture's
    first finished cell in ``out``."""
    from pathlib import Path

    from ..bench.streaming import memory_costs
    from ..models import TrajectoryEncoder
    from ..training.ablation import read_cells

    first = {}
    for c in read_cells(out):
        first.setdefault(c["arch"], Path(out) / c["cell"] / "best")
    return memory_costs({arch: TrajectoryEncoder.from_pretrained(d) for arch, d in first.items()})
