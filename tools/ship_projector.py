"""Assemble a projector folder under models/ from a finished alignment run.

    python tools/ship_projector.py runs/align_ml models/projector_smollm2_gru \
        --encoder models/bite_r2r_7d_gru --align-command "bitnav align ..."

Copies the best projector (weights, config), the run's metrics and results, draws the
alignment curve, writes the fixed-input regression record that tests/test_shipped_models.py
checks, and generates the card from those files. Nothing is typed by hand.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from shipping import start_model_folder

from bitnav.bridge.alignment import check_projector_encoder
from bitnav.bridge.projector import TrajectoryProjector
from bitnav.io import write_json
from bitnav.models import TrajectoryEncoder
from bitnav.models.card import projector_card, projector_fixed_input_record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="alignment run folder (holds best/ and results.json)")
    p.add_argument("dest", type=Path, help="the projector folder to write")
    p.add_argument("--encoder", required=True, help="the encoder folder the projector was aligned to")
    p.add_argument("--align-command", required=True, help="the command that aligned it, for the card")
    p.add_argument("--qa-json", help="a `bitnav eval qa` result of this projector, for the card")
    a = p.parse_args()
    best = a.run / "best"
    if not (best / "projector.safetensors").exists() or not (a.run / "results.json").exists():
        sys.exit(f"ship_projector: {a.run} is not a finished alignment run (no best/projector.safetensors or results.json)")
    check_projector_encoder(a.encoder, TrajectoryProjector.from_pretrained(best))  # the pair, before anything is written
    start_model_folder(a.run, a.dest, ("projector.safetensors", "projector_config.json"), "align_results.json")
    subprocess.run([sys.executable, "-m", "bitnav", "eval", "curve", str(a.run), "--out",
                    str(a.dest / "alignment_curve.png"), "--metric", "q1,q2,mean,balanced_mean"], check=True)
    record = projector_fixed_input_record(TrajectoryEncoder.from_pretrained(a.encoder),
                                          TrajectoryProjector.from_pretrained(a.dest))
    write_json(a.dest / "fixed_input.json", record)
    print(projector_card(a.dest, a.align_command, a.qa_json, encoder=a.encoder))


if __name__ == "__main__":
    main()
