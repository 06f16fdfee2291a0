"""What the tools share: a model folder started from a run, and an encoder's weights from a checkpoint."""

from __future__ import annotations

import shutil
from pathlib import Path

from safetensors.torch import load_file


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


def encoder_weights(file: Path) -> dict:
    """The encoder's weights in ``file``: a saved encoder's as they are, a training checkpoint's
    ``encoder.`` entries without the prefix (its summary read-out dropped)."""
    state = load_file(str(file))
    if any(k.startswith("encoder.") for k in state):
        state = {k.removeprefix("encoder."): v for k, v in state.items() if k.startswith("encoder.")}
    return state


def projector_weights(file: Path) -> dict:
    """The projector's weights in an alignment checkpoint ``file``: as they are, or, where answer
    heads trained beside it, its ``projector.`` entries without the prefix (the heads dropped)."""
    state = load_file(str(file))
    if any(k.startswith("projector.") for k in state):
        state = {k.removeprefix("projector."): v for k, v in state.items() if k.startswith("projector.")}
    return state
