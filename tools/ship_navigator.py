"""Assemble a navigator folder under models/ from a finished train-nav run.

    python tools/ship_navigator.py runs/nav_bite models/nav_smollm2_bite \
        --train-command "bitnav train-nav ..." [--eval-json docs/nav/nav.json]

Copies the best navigator (projector, LoRA adapters, nav_config.json), the run's metrics and
results, and writes the card from those files. The frozen encoder is recorded by its shipped
folder name when it is one of models/, so the folder works from any checkout.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from shipping import start_model_folder

from bitnav.io import write_json, write_text
from bitnav.models.api import shipped_model


def card(dest: Path, nav: dict, results: dict, command: str, eval_json: Path | None, run: Path) -> str:
    setup = nav["setup"]
    lines = ["---", "library_name: bitnav", "tags:", "- bitnav", "- navigation", "- r2r", "---", "",
             f"# {dest.name}", "",
             f"The navigator of Fig. 1, setup `{setup}`: the next action (forward, turn left, turn right, stop) "
             f"from {'the memory token alone' if setup == 'bite_only' else 'the instruction'}"
             f"{' and the BITE memory token' if setup == 'bite' else ''}"
             f"{' and the fixed summary token' if setup == 'summary' else ''}"
             f"{' and every past action as text' if setup == 'text_history' else ''}"
             f"{' and the last action line only' if setup == 'no_history' else ''}, "
             f"with {nav['lm']} frozen. Trained: "
             + ", ".join(p for p in ("the projector" if setup in ("bite", "summary", "bite_only") else "",
                                     f"LoRA adapters of rank {nav['lora_rank']} on q/v" if nav["lora_rank"] else "")
                         if p) + ". Blind: no images on the CPU.", "",
             "## Training", "", "```bash", command, "```", "",
             f"{results['global_step']} steps of {nav['batch_size']} decisions (R2R train, follower actions, "
             f"class balance {nav['class_balance']}), {results['train_seconds']:.0f} s of training steps on 2 CPU "
             f"cores; validation on the first {nav['val_episodes']} val_unseen episodes (official actions) at step "
             f"{results['best_step']}: " + ", ".join(f"{k} {v:.3f}" for k, v in (results.get("best") or {}).items()),
             ""]
    if eval_json:
        res = json.loads(Path(eval_json).read_text())
        rows = [r for r in res["setups"].values() if r["setup"] == setup]  # this run's row where several share a setup
        row = next((r for r in rows if Path(r.get("run", "")).resolve() in (run.resolve(), run.resolve().parent)),
                   rows[0] if len(rows) == 1 else None)
        if row:
            o = row["open_loop"]
            lines += ["## Held-out val_unseen (`bitnav eval nav`)", "",
                      f"{res['episodes']} episodes, {o['decisions']} decisions: accuracy {o['accuracy']:.3f}, "
                      f"balanced {o['balanced']:.3f}, stop F1 {o['stop']['f1']:.3f}; per class "
                      + ", ".join(f"{k} {v['accuracy']:.3f}" for k, v in o["per_class"].items()) + ".", ""]
    lines += ["## Loading", "", "```python", "from bitnav.evaluation.navigation_run import load_navigator", "",
              f'model, cfg = load_navigator("models/{dest.name}")', "```", "",
              "`examples/navigate.py` runs it as a robot would: an action at every step, the memory stepped.", ""]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="train-nav run folder (holds best/ and results.json)")
    p.add_argument("dest", type=Path, help="the navigator folder to write")
    p.add_argument("--train-command", required=True, help="the command that trained it, for the card")
    p.add_argument("--eval-json", type=Path, help="a `bitnav eval nav` result holding this setup, for the card")
    a = p.parse_args()
    best = a.run / "best"
    if not (best / "nav_config.json").exists() or not (a.run / "results.json").exists():
        sys.exit(f"ship_navigator: {a.run} is not a finished train-nav run (no best/nav_config.json or results.json)")
    start_model_folder(a.run, a.dest, ("projector.safetensors", "projector_config.json"), "train_results.json")
    if (best / "lora").exists():
        shutil.copytree(best / "lora", a.dest / "lora")
        for extra in (a.dest / "lora" / "README.md",):  # peft's empty model card
            extra.unlink(missing_ok=True)
    meta = json.loads((best / "nav_config.json").read_text())
    enc = Path(meta["nav"]["checkpoint"])
    if enc.resolve() == shipped_model(enc.name).resolve():
        meta["nav"]["checkpoint"] = enc.name  # resolved through models/ by load_navigator
    write_json(a.dest / "nav_config.json", meta)
    results = json.loads((a.run / "results.json").read_text())
    write_text(a.dest / "README.md", card(a.dest, meta["nav"], results, a.train_command, a.eval_json, a.run))
    print(f"wrote {a.dest}")


if __name__ == "__main__":
    main()
