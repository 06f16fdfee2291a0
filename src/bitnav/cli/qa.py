"""``bitnav eval qa``: the trajectory-QA evaluation of Sec. IV-C."""

from __future__ import annotations

from pathlib import Path

from ..bridge.prompts import SETUPS
from ..io import write_json
from ..queries import QUERIES
from .common import positive_int


def register(esub) -> None:
    p = esub.add_parser(
        "qa", help="trajectory QA: BITE token vs no history vs text history",
        description="Asks each query at the end of each trajectory in three setups (bite: one <traj> token; "
                    "no_history; text_history: all past actions in the prompt). Default trajectories: the "
                    "paper's protocol, 10 random trajectories of every length 20-124, seed 0. Writes the JSON "
                    "(accuracy[setup][query] overall and by bin, token counts by step with the Qwen3 tokenizer "
                    "and the backend's), and beside it qa_table.md (Table I) and the Fig. 7 figures.")
    p.add_argument("--checkpoint", required=True, help="the frozen encoder")
    p.add_argument("--projector", required=True, help="alignment run folder or saved projector folder")
    p.add_argument("--lm", default="smollm2", help="language model spec (default smollm2)")
    p.add_argument("--json", required=True, metavar="OUT.json")
    p.add_argument("--trajectories", help="JSON lines with an 'actions' list each (instead of the protocol)")
    p.add_argument("--queries", nargs="+", default=list(QUERIES), choices=list(QUERIES),
                   help="default: all (q1, q2 of the paper and the navigator's queries)")
    p.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    p.add_argument("--per-length", type=positive_int, default=10, help="protocol trajectories per length")
    p.add_argument("--history-per-length", type=positive_int, metavar="N",
                   help="text_history answers only the first N trajectories of every length (it decodes one "
                        "trajectory at a time over a prompt of up to ~1,000 tokens; default: all)")
    p.add_argument("--max-new-tokens", type=positive_int, default=24,
                   help="reply length cap (default 24: room for a sentence from the baselines)")
    p.add_argument("--batch-size", type=positive_int, default=16)
    p.add_argument("--fp32", action="store_true",
                   help="run the language model in float32 (default: bfloat16 autocast, as alignment trains)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_qa)

    r = esub.add_parser("qa-report", help="redraw Table I and the Fig. 7 figures from a QA JSON",
                        description="Reads the JSON of `bitnav eval qa` and writes qa_table.md and the figures "
                                    "beside it again, without asking the model anything.")
    r.add_argument("json", metavar="QA.json")
    r.set_defaults(func=cmd_qa_report)


def cmd_qa_report(args) -> dict:
    import json

    from ..errors import InputError
    from ..evaluation.qa_report import write_report

    try:
        out = json.loads(Path(args.json).read_text())
        print(write_report(out, Path(args.json).parent))
    except FileNotFoundError:
        raise InputError(f"{args.json}: no such file") from None
    except (json.JSONDecodeError, AttributeError, KeyError, StopIteration, TypeError) as e:
        raise InputError(f"{args.json}: not a `bitnav eval qa` result ({type(e).__name__}: {e})") from None
    return {"json": args.json}


def cmd_qa(args) -> dict:
    from ..bridge.alignment import TrajectoryLM
    from ..bridge.backends import qwen3_tokenizer
    from ..bridge.projector import TrajectoryProjector
    from ..bridge.prompts import chat
    from ..data.procedural import evaluation_trajectories
    from ..data.trajectories import read_jsonl_trajectories
    from ..evaluation.qa import evaluate_qa, first_per_length, token_counts
    from ..evaluation.qa_report import write_report
    from ..training.align import AlignConfig, build_model

    trajs = (read_jsonl_trajectories(args.trajectories) if args.trajectories
             else evaluation_trajectories(per_length=args.per_length))
    projector = TrajectoryProjector.from_pretrained(args.projector)
    tlm: TrajectoryLM = build_model(AlignConfig(checkpoint=args.checkpoint, lm=args.lm), projector=projector)
    subsets = {"text_history": first_per_length(trajs, args.history_per_length)} if args.history_per_length else None
    res = evaluate_qa(tlm, trajs, tuple(args.queries), tuple(args.setups), args.batch_size, args.max_new_tokens,
                      progress=not args.no_progress, bf16=not args.fp32, subsets=subsets)
    steps = list(range(1, 125))
    qwen = qwen3_tokenizer()
    qwen.add_special_tokens({"additional_special_tokens": ["<traj>"]})
    tokens = {"steps": steps,
              "qwen3": token_counts(qwen, lambda t: chat(qwen, t), args.queries[0], steps),
              "backend": token_counts(tlm.lm.tokenizer, tlm.format_prompt, args.queries[0], steps)}
    out = {"trajectories": len(trajs), "source": args.trajectories or "protocol 20-124 x %d, seed 0" % args.per_length,
           "lm": args.lm, "max_new_tokens": args.max_new_tokens,
           "precision": {s: "float32" if args.fp32 or s == "text_history" else "bfloat16 autocast"
                         for s in args.setups},
           "answered": {s: len(res["per_item"][s]["index"]) for s in args.setups}, "checkpoint": args.checkpoint, "projector": args.projector,
           "projector_config": projector.config.to_dict(), "accuracy": res["accuracy"],
           "tokens": tokens, "lengths": [len(t) for t in trajs], "per_item": res["per_item"]}
    write_json(args.json, out)
    print(write_report(out, Path(args.json).parent))
    q3 = tokens["qwen3"]
    print("tokens at step 124 (Qwen3): " + ", ".join(f"{s} {v[-1]}" for s, v in q3.items()))
    return out
