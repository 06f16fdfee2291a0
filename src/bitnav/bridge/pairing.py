"""Which encoder a projector or navigator belongs to, and loading the pair.

A projector is trained on one encoder's outputs; its config records that encoder's weights
digest (``encoder_sha256``) and, for shipped folders, its folder name. Everything that joins
an encoder to a projector goes through :func:`check_projector_encoder` first, before a
language model is loaded, so a wrong pair costs no model load.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from ..errors import InputError
from ..io import file_sha256
from ..models.api import shipped_model
from ..models.encoder import WEIGHTS_NAME, TrajectoryEncoder, resolve_checkpoint
from .alignment import TrajectoryLM
from .backends import LanguageModel, load_language_model
from .projector import TrajectoryProjector, input_dim, projector_for


def check_projector_encoder(checkpoint, projector: TrajectoryProjector) -> None:
    """Refuse a projector trained on another encoder (weights or configuration digest) or for
    another output size."""
    encoder = TrajectoryEncoder.from_pretrained(checkpoint)
    _check_pair(checkpoint, encoder, encoder_sha(checkpoint), projector)


def encoder_sha(checkpoint) -> str:
    """Digest of an encoder checkpoint's weights file: what a projector records as its pair."""
    return file_sha256(resolve_checkpoint(checkpoint) / WEIGHTS_NAME)


def encoder_config_sha(checkpoint) -> str:
    """Digest of an encoder checkpoint's configuration (the ``encoder`` section of its
    config.json, keys sorted): the same weights read with another configuration (turns of
    another angle, say) are another encoder."""
    cfg = json.loads((resolve_checkpoint(checkpoint) / "config.json").read_text())["encoder"]
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()


def _check_pair(checkpoint, encoder: TrajectoryEncoder, sha: str, projector: TrajectoryProjector) -> None:
    cfg = projector.config
    if cfg.input != "summary":
        if not cfg.encoder_sha256:
            raise InputError("projector records no encoder digest (encoder_sha256 is empty), so nothing says "
                             f"it belongs to {checkpoint}; realign it with `bitnav align`")
        if cfg.encoder_sha256 != sha:
            raise InputError(f"projector was trained on a different encoder checkpoint than {checkpoint} "
                             "(weights digest differs)")
        if cfg.encoder_config_sha256 and cfg.encoder_config_sha256 != encoder_config_sha(checkpoint):
            raise InputError(f"projector was trained on {checkpoint}'s weights read with another configuration "
                             "(config.json digest differs)")
    if cfg.in_dim != input_dim(encoder.config, cfg.input):
        raise InputError(f"projector takes {cfg.in_dim}-D {cfg.input!r} input, {checkpoint} gives "
                         f"{input_dim(encoder.config, cfg.input)}-D")


def encoder_folder(name_or_path, needed_by) -> Path:
    """An encoder folder named in a projector's or navigator's config: the path as recorded
    when it exists, else the shipped folder of that name. A missing one is one line that
    names it and how to restore it."""
    path = Path(str(name_or_path))
    if path.exists():
        return path
    if shipped_model(path.name).exists():
        return shipped_model(path.name)
    raise InputError(f"{needed_by} needs the encoder folder {path.name}, which is not in this checkout "
                     f"(restore it with `git checkout COMMIT -- models/{path.name}`, COMMIT from models/README.md)")


def projector_encoder(projector_dir) -> Path:
    """The encoder folder a projector folder was aligned to: the shipped folder it names
    (``encoder``, written when it is shipped), else the alignment run's ``checkpoint``."""
    cfg_file = Path(projector_dir) / "projector_config.json"
    try:
        cfg = json.loads(cfg_file.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{cfg_file}: cannot read the projector config ({type(e).__name__})") from None
    run = cfg.get("align") or cfg.get("nav") or {}
    name = cfg.get("encoder") or run.get("checkpoint")
    if not isinstance(name, str) or not name:
        raise InputError(f"{cfg_file}: names no encoder folder (pass the encoder to load_trajectory_lm)")
    return encoder_folder(name, f"projector {Path(projector_dir).name}")


def load_pair(projector_dir, lm: str | LanguageModel | None = None, device: str | None = None) -> TrajectoryLM:
    """:meth:`TrajectoryLM.from_pretrained`: the projector folder, its encoder, its language model."""
    projector = TrajectoryProjector.from_pretrained(projector_dir)
    return load_trajectory_lm(projector_encoder(projector_dir), lm or projector.config.lm_name, projector,
                              device=device)


def load_trajectory_lm(checkpoint, lm: str | LanguageModel, projector: TrajectoryProjector | None = None,
                       projector_input: str = "pooled", projector_hidden: int = 1024, seed: int = 0,
                       device: str | None = None) -> TrajectoryLM:
    """Encoder folder + language model (a ``--lm`` spec or a loaded model, on ``device``) + projector.
    The frozen encoder stays on the CPU, as the streaming memory on a robot does; its vectors
    move to the language model's device.

    Without ``projector`` a fresh one is built for ``projector_input``. A given projector is
    checked against the encoder (output size, weights digest) before the language model is
    loaded, so a mismatch costs no model load.
    """
    encoder = TrajectoryEncoder.from_pretrained(checkpoint)
    sha = encoder_sha(checkpoint)
    if projector is not None:
        _check_pair(checkpoint, encoder, sha, projector)
    model = load_language_model(lm, device=device) if isinstance(lm, str) else lm
    if projector is None:
        torch.manual_seed(seed)
        projector = projector_for(encoder.config, projector_input, model.hidden_size, model.name, projector_hidden,
                                  encoder_sha256=sha, encoder_config_sha256=encoder_config_sha(checkpoint))
    return TrajectoryLM(encoder, projector, model)
