"""``bitnav eval nav`` as one call: a trained navigator on val_unseen, open and closed loop."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..bridge.alignment import TrajectoryLM, load_trajectory_lm
from ..bridge.backends import load_language_model
from ..bridge.lora import load_lora
from ..bridge.projector import TrajectoryProjector
from ..bridge.prompts import nav_user_text
from ..data.navigation import navigation_episodes
from ..errors import InputError
from ..io import check_output_path, write_json, write_text
from .navigation import closed_loop, open_loop


def load_navigator(run: str | Path) -> tuple[TrajectoryLM, dict]:
    """A saved navigator (``best/`` of a train-nav run, or that folder itself) and its config."""
    run = Path(run)
    folder = run / "best" if (run / "best" / "nav_config.json").exists() else run
    meta_file = folder / "nav_config.json"
    if not meta_file.exists():
        raise InputError(f"{run}: no nav_config.json here or in {run / 'best'} (not a navigator)")
    cfg = json.loads(meta_file.read_text())["nav"]
    projector = TrajectoryProjector.from_pretrained(folder)
    lm = load_language_model(cfg["lm"])
    if (folder / "lora").exists():
        load_lora(lm, folder / "lora")
    return load_trajectory_lm(cfg["checkpoint"], lm, projector), cfg


def prompt_tokens(tlm: TrajectoryLM, setup: str, instruction: str, steps=(1, 62, 124)) -> dict[int, int]:
    """Prompt tokens of one decision after ``t`` actions (a random path), for each t."""
    from ..data.procedural import random_trajectories

    acts = random_trajectories(1, 0, max(steps), max(steps))[0]
    return {t: len(tlm.lm.tokenizer(tlm.format_prompt(nav_user_text(setup, instruction, acts[:t])),
                                    add_special_tokens=False)["input_ids"]) for t in steps}


def run_eval_nav(run, out_json, episodes: int = 200, closed: int = 50, vlnce=None, progress: bool = True) -> dict:
    out_json = check_output_path(out_json, "--json")
    tlm, cfg = load_navigator(run)
    val = navigation_episodes(vlnce or cfg.get("vlnce"), cfg.get("val_split", "val_unseen"), "gt", progress=False)
    rng = np.random.default_rng(0)  # the same episodes for every setup
    order = rng.permutation(len(val))
    chosen = [val[i] for i in order[:episodes]]
    res = {"run": str(run), "setup": cfg["setup"], "config": cfg, "episodes": len(chosen),
           "open_loop": open_loop(tlm, cfg["setup"], chosen, progress=progress, bf16=cfg.get("bf16", True)),
           "tokens_per_decision": prompt_tokens(tlm, cfg["setup"], chosen[0].instruction)}
    if closed:
        res["closed_loop"] = closed_loop(tlm, cfg["setup"], [val[i] for i in order[:closed]], progress=progress,
                                         bf16=cfg.get("bf16", True))
    write_json(out_json, res)
    write_text(Path(out_json).with_suffix(".md"), nav_table({cfg["setup"]: res}))
    print(nav_table({cfg["setup"]: res}))
    return res


def nav_table(results: dict[str, dict]) -> str:
    """One row per setup: open-loop accuracy, balanced, per class, stop F1, tokens; closed loop."""
    head = ["setup", "accuracy", "balanced", "forward", "turn left", "turn right", "stop", "stop F1",
            "tokens @124", "success (free space)", "SPL", "stopped"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for setup, r in results.items():
        o = r["open_loop"]
        pc = [o["per_class"].get(c, {}).get("accuracy", float("nan")) for c in ("forward", "turn left", "turn right",
                                                                                 "stop")]
        c = r.get("closed_loop") or {}
        cells = [setup, o["accuracy"], o["balanced"], *pc, o["stop"]["f1"],
                 r["tokens_per_decision"].get(124, r["tokens_per_decision"].get("124")),
                 c.get("success", float("nan")), c.get("spl", float("nan")), c.get("stopped", float("nan"))]
        rows.append("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in cells) + " |")
    return "\n".join(rows) + "\n"
