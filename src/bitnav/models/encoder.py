"""The trajectory encoder E_tau: backbone, masked mean-pool (Eq. 10), head (Eq. 11), L2 norm (Eq. 12)."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm.auto import tqdm

from .._version import __version__
from ..errors import InputError
from ..features.actions import Kinematics
from ..features.motion import motion_features_ragged
from ..io import atomic_folder, atomic_path, file_sha256, hub_snapshot, write_json
from .backbones import build_backbone
from .config import EncoderConfig

WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
MODEL_TYPE = "bitnav-trajectory-encoder"


@dataclass
class EncoderOutput:
    z: torch.Tensor  # (B, z_dim) unit embedding, Eq. (12) (with the heading slot, if any, at the end)
    u: torch.Tensor  # (B, z_dim) before normalisation, Eq. (11) (and v beside it)
    hidden: torch.Tensor  # (B, head_hidden) sigma(W_1 h-bar + b_1)
    pooled: torch.Tensor  # (B, pooled_dim) masked mean-pool h-bar, Eq. (10)
    # (B, pooled_dim + heading_dims) [h-bar; v / |v|]: h-bar and the heading slot's unit vector
    # (None without a slot), a projector input that sees the slot at full weight
    pooled_slot: torch.Tensor | None = None


def masked_mean(h: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Mean of ``h`` (B, T, C) over the first ``lengths[b]`` steps of each row -> (B, C)."""
    T = h.shape[1]
    mask = (torch.arange(T, device=h.device)[None, :] < lengths.to(h.device)[:, None]).to(h.dtype)  # (B, T)
    return (h * mask[..., None]).sum(1) / lengths.to(h.device, h.dtype)[:, None]


def pad_features(features: Sequence[np.ndarray] | np.ndarray, offsets: np.ndarray | None = None,
                 dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad ragged features into (B, T_max, F) with zeros; return ``(x, lengths)``."""
    if offsets is not None:
        flat = torch.from_numpy(np.ascontiguousarray(features))
        lengths = torch.from_numpy(np.diff(offsets))
        B, T = len(lengths), int(lengths.max())
        x = torch.zeros(B, T, flat.shape[1], dtype=dtype)
        mask = torch.arange(T)[None, :] < lengths[:, None]  # (B, T)
        x[mask] = flat.to(dtype)
        return x, lengths
    seqs = [torch.as_tensor(f, dtype=dtype) for f in features]
    return nn.utils.rnn.pad_sequence(seqs, batch_first=True), torch.tensor([len(s) for s in seqs])


class ProjectionHead(nn.Module):
    """Eq. (11): u = W_2 sigma(W_1 h-bar + b_1) + b_2, with sigma = ReLU; with a heading
    slot also v = W_4 sigma(W_3 sg(h-bar) + b_3) + b_4, returned after u. The slot reads
    h-bar through a stop-gradient: what trains it never changes the rest of the encoder,
    unless training sets ``slot_grad`` (the share of the slot's gradient let through to h-bar).
    With ``slot_in`` the slot reads an input of that size instead (``slot_from``: the last
    feature row's heading, ``EncoderConfig.slot_input``)."""

    slot_grad: float = 0.0

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, slot_dim: int = 0, slot_hidden: int = 64,
                 slot_in: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)  # W_1
        self.fc2 = nn.Linear(hidden_dim, out_dim)  # W_2
        self.fc3 = nn.Linear(slot_in or in_dim, slot_hidden) if slot_dim else None  # W_3: the heading slot
        self.fc4 = nn.Linear(slot_hidden, slot_dim) if slot_dim else None  # W_4
        self.slot_in = slot_in

    def forward(self, pooled: torch.Tensor, slot_from: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """h-bar (B, in_dim) -> (hidden (B, hidden_dim), [u, v] (B, out_dim + slot_dim))."""
        hidden = torch.relu(self.fc1(pooled))
        u = self.fc2(hidden)
        if self.fc3 is None:
            return hidden, u
        if self.slot_in:
            if slot_from is None or slot_from.shape[-1] != self.slot_in:
                raise InputError(f"this encoder's heading slot reads the last feature row's heading ({self.slot_in} "
                                 "numbers): pass slot_from")
            into = slot_from.to(pooled.dtype)
        else:
            into = pooled.detach()
            if self.slot_grad:  # the value of h-bar, slot_grad times its gradient
                into = self.slot_grad * pooled + (1.0 - self.slot_grad) * into
        return hidden, torch.cat([u, self.fc4(torch.relu(self.fc3(into)))], dim=-1)


# checkpoints written before the head had named layers (an nn.Sequential)
_LEGACY_HEAD_KEYS = {"head.0.": "head.fc1.", "head.2.": "head.fc2."}


def _rename_legacy_head(state_dict, prefix, *args):
    for key in list(state_dict):
        for old, new in _LEGACY_HEAD_KEYS.items():
            if key.startswith(prefix + old):
                state_dict[prefix + new + key[len(prefix + old):]] = state_dict.pop(key)


class TrajectoryEncoder(nn.Module):
    """BITE (``arch="bigru"``) or an ablation encoder, all with the same pool and head."""

    def __init__(self, cfg: EncoderConfig = EncoderConfig()):
        super().__init__()
        self.config = cfg
        self.backbone = build_backbone(cfg)
        slot_in = len(cfg.slot_columns) if cfg.slot_columns else None
        self.head = ProjectionHead(cfg.pooled_dim, cfg.head_hidden, cfg.embed_dim, cfg.heading_dims,
                                   cfg.heading_hidden, slot_in)
        self._register_load_state_dict_pre_hook(_rename_legacy_head)

    # ------------------------------------------------------------------ forward
    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> EncoderOutput:
        """Encode padded motion features.

        Args:
            x: (B, T, F) motion features, zero-padded after each row's length.
            lengths: (B,) valid steps per row, each >= 1.
        """
        if x.ndim != 3 or x.shape[-1] != self.config.input_dim:
            raise InputError(f"expected features of shape (B, T, {self.config.input_dim}) for feature set "
                             f"{self.config.feature_set!r}, got {tuple(x.shape)}")
        h = self.backbone(x, lengths)  # (B, T, step_dim)
        return self.head_outputs(self.pool(h.float(), lengths), self.slot_from(x, lengths))  # h-bar: Eq. (10)

    def slot_from(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor | None:
        """What a ``slot_input: heading`` slot reads: each row's last valid (sin, cos) (B, 2); else None."""
        cols = self.config.slot_columns
        if cols is None:
            return None
        last = x[torch.arange(x.shape[0], device=x.device), lengths.to(x.device) - 1]
        return last[:, list(cols)].float()

    def pool(self, h: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """h-bar from per-step outputs (B, T, step_dim): the masked mean of Eq. (10), and with
        ``pooling="mean_last"`` the output at each row's last valid step beside it. A causal
        encoder's mean weights the start as much as the end, but only its last output has seen
        where the path ends. ``pooling="mean_ends"`` (Bi-GRU) puts beside the mean the two
        outputs that have seen the whole path: the forward direction's at the last step and the
        backward direction's at the first."""
        mean = masked_mean(h, lengths)
        if self.config.pooling == "mean":
            return mean
        last = h[torch.arange(h.shape[0], device=h.device), lengths.to(h.device) - 1]
        if self.config.pooling == "mean_ends":  # Bi-GRU: [forward | backward] per step
            H = self.config.hidden_size
            return torch.cat([mean, last[:, :H], h[:, 0, H:]], dim=-1)
        return torch.cat([mean, last], dim=-1)

    def head_outputs(self, pooled: torch.Tensor, slot_from: torch.Tensor | None = None) -> EncoderOutput:
        """Eq. (11)-(12) on an already pooled h-bar (B, pooled_dim) (and, for a ``slot_input:
        heading`` slot, the last feature rows' heading columns, :meth:`slot_from`)."""
        hidden, u = self.head(pooled, slot_from)  # (B, head_hidden), (B, z_dim)
        u = u.float()
        z = self.normalize(u)
        with_slot = torch.cat([pooled, self.heading_slot(z)], dim=-1) if self.config.heading_dims else None
        return EncoderOutput(z=z, u=u, hidden=hidden.float(), pooled=pooled, pooled_slot=with_slot)

    def normalize(self, u: torch.Tensor) -> torch.Tensor:
        """Eq. (12): z = u / |u|; with a heading slot each part on its own sphere, the slot at
        norm s and the rest at sqrt(1 - s^2), so that |z| = 1 still."""
        E = self.config.embed_dim
        if not self.config.heading_dims:
            return F.normalize(u, dim=-1)
        a, b = self.config.z_scales
        return torch.cat([a * F.normalize(u[..., :E], dim=-1), b * F.normalize(u[..., E:], dim=-1)], dim=-1)

    def heading_slot(self, z: torch.Tensor) -> torch.Tensor:
        """The unit vector v / |v| of z's heading slot (B, heading_dims); z itself without one."""
        if not self.config.heading_dims:
            return z
        return z[..., self.config.embed_dim:] / self.config.heading_scale

    @property
    def device(self) -> torch.device:
        """Where the weights are (the inputs of :meth:`embed_actions` follow them)."""
        return next(self.parameters()).device

    @property
    def kinematics(self) -> Kinematics:
        return self.config.kinematics

    def featurize(self, actions_list: Sequence[Sequence[int]]) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions -> padded features in this encoder's feature set: ``(x, lengths)``."""
        flat, offsets = motion_features_ragged(actions_list, self.config.feature_set, self.kinematics)
        return pad_features(flat, offsets)

    @torch.no_grad()
    def embed_actions(self, actions_list: Sequence[Sequence[int]], batch_size: int = 512,
                      output: str = "z", progress: bool = False) -> np.ndarray:
        """Embed trajectories given as action lists, in input order.

        Args:
            output: ``z`` (L2-normalised, Eq. 12), ``hidden`` or ``pooled``.
            progress: a progress bar over batches, counted in steps (a batch is read in
                one pass over its longest trajectory).
        Returns:
            float32 array (N, D).
        """
        if len(actions_list) == 0:
            raise InputError("no trajectories to embed")
        was_training = self.training
        self.eval()
        order = np.argsort([len(a) for a in actions_list], kind="stable")  # similar lengths pad less
        out = np.empty((len(actions_list), self.config.output_dim(output)), dtype=np.float32)
        bar = tqdm(total=int(sum(len(a) for a in actions_list)), desc=f"embed ({self.config.arch})", unit="step",
                   unit_scale=True, disable=not progress)
        for s in range(0, len(order), batch_size):
            idx = order[s:s + batch_size]
            x, lengths = self.featurize([actions_list[i] for i in idx])
            out[idx] = getattr(self(x.to(self.device), lengths), output).float().cpu().numpy()
            bar.update(int(lengths.sum()))
        bar.close()
        self.train(was_training)
        return out

    @torch.no_grad()
    def prefix_embeddings(self, actions: Sequence[int], output: str = "z") -> np.ndarray:
        """The memory after every step: row t is the output for ``actions[:t + 1]``, (T, D).

        A causal encoder (``gru``, ``lstm``) reads the sequence once: the masked mean of a
        prefix is the running mean of the outputs. Other encoders encode every prefix.
        """
        self.config.output_dim(output)
        T = len(actions)
        if T == 0:
            raise InputError("no actions: the memory of an empty path has no prefixes")
        was_training = self.training
        self.eval()
        if self.config.arch in ("gru", "lstm"):
            x, lengths = self.featurize([actions])
            h = self.backbone(x.to(self.device), lengths)[0].float()  # (T, step_dim)
            pooled = h.cumsum(0) / torch.arange(1, T + 1, dtype=h.dtype, device=h.device)[:, None]  # (T, step_dim)
            if self.config.pooling == "mean_last":
                pooled = torch.cat([pooled, h], dim=1)  # each prefix's last output is its row
            slot_from = None if self.config.slot_columns is None else x[0][:, list(self.config.slot_columns)].float()
            out = getattr(self.head_outputs(pooled, slot_from), output).cpu().numpy()  # row t is prefix t's last
        else:
            out = self.embed_actions([actions[:t] for t in range(1, T + 1)], output=output)
        self.train(was_training)
        return out

    # ------------------------------------------------------------------ persistence
    def save_pretrained(self, path: str | os.PathLike, extra: dict | None = None) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into a folder (Hugging Face layout),
        as one unit (:func:`~bitnav.io.atomic_folder`); the config records the weights' digest."""
        path = Path(path)
        state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        with atomic_folder(path) as tmp:
            with atomic_path(tmp / WEIGHTS_NAME) as w:
                save_file(state, str(w), metadata={"format": "pt", "model_type": MODEL_TYPE})
            write_json(tmp / CONFIG_NAME, {"model_type": MODEL_TYPE, "bitnav_version": __version__,
                                           "encoder": self.config.to_dict(),
                                           "weights_sha256": file_sha256(tmp / WEIGHTS_NAME), **(extra or {})})
        return path

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, map_location: str = "cpu") -> "TrajectoryEncoder":
        """Load a folder written by :meth:`save_pretrained`, or a training run folder
        (its ``best/`` checkpoint). Never unpickles anything."""
        folder = resolve_checkpoint(path)
        cfg, state = _read_pair(folder, map_location)
        model = cls(cfg)
        _rename_legacy_head(state, "")
        _check_finite(state, folder / WEIGHTS_NAME)
        expected = model.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        wrong = [k for k in expected if k in state and state[k].shape != expected[k].shape]
        if missing or unexpected or wrong:
            detail = "; ".join(filter(None, [
                f"missing {', '.join(missing[:3])}" if missing else "",
                f"unexpected {', '.join(unexpected[:3])}" if unexpected else "",
                f"shape of {wrong[0]} is {tuple(state[wrong[0]].shape)}, config needs "
                f"{tuple(expected[wrong[0]].shape)}" if wrong else "",
            ]))
            raise InputError(f"{folder}: weights do not match config.json ({detail})")
        model.load_state_dict(state)
        model.eval()
        return model


def _read_pair(folder: Path, map_location: str, tries: int = 3):
    """The config and the weights of one save. A config that records the weights' digest
    (``weights_sha256``, every save since bitnav 0.2) must match the file beside it; a
    mismatch is a save in progress, read again, then one line."""
    for attempt in range(tries):
        cfg = _read_config(folder / CONFIG_NAME)
        want = _stored_digest(folder / CONFIG_NAME)
        try:
            state = load_file(str(folder / WEIGHTS_NAME), device=map_location)
            got = file_sha256(folder / WEIGHTS_NAME) if want else None
        except FileNotFoundError:  # the instant between the two renames of a save
            got = ""
        except Exception as e:  # safetensors raises its own error types
            raise InputError(f"{folder / WEIGHTS_NAME}: unreadable weights ({e})") from None
        if want is None or got == want:
            return cfg, state
        time.sleep(0.05 * (attempt + 1))
    raise InputError(f"{folder}: {CONFIG_NAME} and {WEIGHTS_NAME} are from different saves (weights digest "
                     "differs; a save was in progress or a file was replaced by hand)")


def _stored_digest(path: Path) -> str | None:
    try:
        d = json.loads(path.read_text()).get("weights_sha256")
    except (OSError, ValueError, AttributeError):
        return None
    return d if isinstance(d, str) and d else None


def _read_config(path: Path) -> EncoderConfig:
    """The encoder configuration of a checkpoint's ``config.json``; a bad file, a
    missing ``encoder`` entry or a bad value (``hidden_size: "256"``) is refused with
    the file named."""
    try:
        meta = json.loads(path.read_text())
        return EncoderConfig.from_dict(meta["encoder"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise InputError(f"{path}: not an encoder config ({e})") from None
    except InputError as e:
        raise InputError(f"{path}: {e}") from None


def _check_finite(state: dict, path: Path) -> None:
    """Refuse weights that hold NaN or infinities (a run that diverged): they would
    embed everything to NaN without a word."""
    for name, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise InputError(f"{path}: tensor {name} holds NaN or infinite values; "
                             "this checkpoint cannot be used")


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """The folder holding config.json + model.safetensors: ``path`` itself or ``path/best``."""
    path = Path(path)
    for cand in (path, path / "best"):
        if (cand / WEIGHTS_NAME).exists() and (cand / CONFIG_NAME).exists():
            return cand
    if not path.exists():
        hub = hub_snapshot(str(path), "checkpoint")  # owner/name on the Hugging Face Hub
        if hub is not None:
            return resolve_checkpoint(hub)
        raise InputError(f"{path}: checkpoint not found")
    raise InputError(f"{path}: no {CONFIG_NAME} + {WEIGHTS_NAME} here or in {path / 'best'}")


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
