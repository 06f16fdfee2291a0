"""What tools/ship_encoder.py and tools/ship_projector.py share: a model folder started from a run."""

from __future__ import annotations

import shutil
from pathlib import Path


def start_model_folder(run: Path, dest: Path, weights: tuple[str, ...], results_name: str,
                       source: Path | None = None) -> None:
    """Replace ``dest`` with the run's best ``weights`` files (or those in ``source``), its
    metrics.jsonl and its results.json (as ``results_name``)."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for name in weights:
        shutil.copy2((source or run / "best") / name, dest / name)
    shutil.copy2(run / "metrics.jsonl", dest / "metrics.jsonl")
    shutil.copy2(run / "results.json", dest / results_name)
