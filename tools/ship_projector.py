"""Assemble a projector folder under models/ from a finished alignment run.

    python tools/ship_projector.py runs/align_ml models/projector_smollm2_gru \
        --encoder models/bite_r2r_7d_gru_route --align-command "bitnav align ..."

Copies the best projector (weights, config), or with ``--step N`` the projector of the run's
checkpoint at step N, the run's metrics and results, draws the alignment curve, writes the fixed-input regression record that tests/test_shipped_models.py
checks, and generates the card from those files. Nothing is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from shipping import projector_weights, start_model_folder

from bitnav.bridge.pairing import check_projector_encoder
from bitnav.bridge.projector import TrajectoryProjector
from bitnav.io import write_json
from bitnav.models import TrajectoryEncoder
from bitnav.models.card import projector_card, projector_fixed_input_record


def export_step(run: Path, step: int) -> Path:
    """The projector of ``run``'s checkpoint at ``step`` as a projector folder (``run/step-N``),
    under best/'s config and with that step's validation figures."""
    ckpt = run / "checkpoints" / f"step-{step:07d}" / "model.safetensors"
    if not ckpt.exists():
        sys.exit(f"ship_projector: {ckpt} not found (only the last checkpoints of a run are kept)")
    proj = TrajectoryProjector.from_pretrained(run / "best")
    proj.load_state_dict(projector_weights(ckpt))
    meta = json.loads((run / "best" / "projector_config.json").read_text())
    extra = {k: v for k, v in meta.items() if k not in ("bitnav_version", "projector", "step", "val")}
    val = [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
           if r.get("split") == "val" and r.get("step") == step]
    return proj.save_pretrained(run / f"step-{step}", extra={**extra, "step": step,
                                                             **({"val": val[-1]} if val else {})})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="alignment run folder (holds best/ and results.json)")
    p.add_argument("dest", type=Path, help="the projector folder to write")
    p.add_argument("--encoder", required=True, help="the encoder folder the projector was aligned to")
    p.add_argument("--align-command", required=True, help="the command that aligned it, for the card")
    p.add_argument("--qa-json", help="a `bitnav eval qa` result of this projector, for the card")
    p.add_argument("--step", type=int, help="ship the resumable checkpoint of this step instead of best/ "
                   "(e.g. the end of a continuation whose validation mean stayed level)")
    a = p.parse_args()
    best = a.run / "best"
    if not (best / "projector.safetensors").exists() or not (a.run / "results.json").exists():
        sys.exit(f"ship_projector: {a.run} is not a finished alignment run (no best/projector.safetensors or results.json)")
    source = best if a.step is None else export_step(a.run, a.step)
    check_projector_encoder(a.encoder, TrajectoryProjector.from_pretrained(source))  # the pair, before anything is written
    start_model_folder(a.run, a.dest, ("projector.safetensors", "projector_config.json"), "align_results.json", source)
    cfg_file = a.dest / "projector_config.json"  # the pair names the shipped encoder, not the run it was aligned on
    cfg = json.loads(cfg_file.read_text())
    cfg["encoder"] = f"models/{Path(a.encoder).name}"
    write_json(cfg_file, cfg)
    subprocess.run([sys.executable, "-m", "bitnav", "eval", "curve", str(a.run), "--out",
                    str(a.dest / "alignment_curve.png"), "--metric", "q1,q2,mean,balanced_mean"], check=True)
    record = projector_fixed_input_record(TrajectoryEncoder.from_pretrained(a.encoder),
                                          TrajectoryProjector.from_pretrained(a.dest))
    write_json(a.dest / "fixed_input.json", record)
    print(projector_card(a.dest, a.align_command, a.qa_json, encoder=a.encoder, step=a.step))


if __name__ == "__main__":
    main()
