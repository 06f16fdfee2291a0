"""Assemble a shipped encoder folder under models/ from a finished training run.

    python tools/ship_encoder.py RUN_DIR models/NAME --config configs/NAME.yaml \
        --train-command "bitnav train --config configs/NAME.yaml"

Copies the best checkpoint (weights, config), the run's metrics and results, then measures
everything the card and tests/test_shipped_models.py read, with the same library calls the
CLI makes: within-group retrieval on the val_unseen groups, the cross-source benchmark, the
linear probes, the training curve and the fixed-input regression record. The card
(README.md) is generated from those JSON files. Nothing is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from shipping import encoder_weights, start_model_folder

from bitnav.io import write_json
from bitnav.models import TrajectoryEncoder
from bitnav.models.card import encoder_card, fixed_input_record


def bitnav(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "bitnav", *args], check=True)


def export_step(run: Path, step: int) -> Path:
    """The encoder of ``run``'s checkpoint at ``step`` as an encoder folder (``run/step-N``):
    its ``encoder.`` weights (the summary read-out dropped) under best/'s config."""
    ckpt = run / "checkpoints" / f"step-{step:07d}" / "model.safetensors"
    if not ckpt.exists():
        sys.exit(f"ship_encoder: {ckpt} not found (only the last checkpoints of a run are kept)")
    model = TrajectoryEncoder.from_pretrained(run / "best")
    model.load_state_dict(encoder_weights(ckpt))
    train = json.loads((run / "best" / "config.json").read_text()).get("train")
    return model.save_pretrained(run / f"step-{step}", extra={"train": train, "step": step})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="finished training run folder (holds best/ and results.json)")
    p.add_argument("dest", type=Path, help="the model folder to write, e.g. models/bite_r2r_7d_gru_route")
    p.add_argument("--config", type=Path, required=True, help="the YAML the run was trained from (copied beside it)")
    p.add_argument("--train-command", required=True, help="the command(s) that trained it, for the card")
    p.add_argument("--val", default="data/r2r_val_unseen_groups.parquet", help="val_unseen group file")
    p.add_argument("--robustness", action="store_true",
                   help="also measure it on a robot's noisy poses (`bitnav eval robustness`, every preset), for the card")
    p.add_argument("--step", type=int, help="ship the resumable checkpoint of this step instead of best/ "
                   "(e.g. the end of a fine-tune whose validation figure stayed flat)")
    a = p.parse_args()
    best = a.run / "best"
    if not (best / "model.safetensors").exists() or not (a.run / "results.json").exists():
        sys.exit(f"ship_encoder: {a.run} is not a finished run (no best/model.safetensors or results.json)")
    source = None if a.step is None else export_step(a.run, a.step)
    start_model_folder(a.run, a.dest, ("model.safetensors", "config.json"), "train_results.json", source)
    shutil.copy2(a.config, a.dest / a.config.name)
    d = str(a.dest)
    bitnav("eval", "retrieval", "--checkpoint", d, "--data", a.val, "--json", f"{d}/val_unseen_retrieval.json")
    bitnav("eval", "cross-source", "--checkpoint", d, "--json", f"{d}/cross_source.json")
    bitnav("eval", "probe", "--checkpoint", d, "--json", f"{d}/probes.json")
    bitnav("eval", "curve", str(a.run), "--out", f"{d}/training_curve.png")
    if a.robustness:
        bitnav("eval", "robustness", "--checkpoint", d, "--json", f"{d}/robustness.json", "--no-progress")
    write_json(a.dest / "fixed_input.json", fixed_input_record(TrajectoryEncoder.from_pretrained(a.dest)))
    print(encoder_card(a.dest, a.train_command))


if __name__ == "__main__":
    main()
