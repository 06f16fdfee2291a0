"""Configuration of encoder training: one dataclass, stored in every checkpoint and results file."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import yaml

from ..configs import check_float, check_int, check_type, from_known_keys
from ..data.follower import parse_policy
from ..data.robot import NoisyExecutions
from ..errors import InputError
from ..losses.summary import HEADING_CLASSES, SUMMARY_TARGET_SETS
from ..models.autotune import check_impl_choice
from ..models.config import EncoderConfig


@dataclass
class TrainConfig:
    data: str = ""  # training group file (.parquet)
    val: str | None = None  # validation group file
    out: str = "runs/bite"  # run folder
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    epochs: int = 20
    groups_per_batch: int = 6  # B_G of Eq. (7): 6 groups x 10 = 60 trajectories
    accum_steps: int = 1  # batches averaged per optimiser step (global batch = B_G x world x accum)
    optimizer: str = "adamw"  # adamw | adam | sgd
    lr: float = 1e-3
    weight_decay: float = 1e-4
    momentum: float = 0.9  # sgd only
    schedule: str = "cosine"  # cosine | constant (both after linear warm-up)
    warmup_steps: int = 200
    min_lr_ratio: float = 0.05  # cosine floor, as a fraction of lr
    grad_clip: float = 1.0  # max global gradient norm; 0 disables
    tau: float = 0.07  # InfoNCE temperature, Eq. (13)
    seed: int = 0
    bf16: bool = False  # bfloat16 autocast for the encoder's forward pass
    length_buckets: int = 1  # >1: batch groups of similar length (see GroupBatchSampler)
    hard_negative_ratio: float = 0.0  # share of batches built around the nearest end poses
    summary_weight: float = 0.0  # >0: add this times the summary read-out MSE (losses/summary.py; 7d only)
    summary_targets: str = "all"  # the read-out's targets: "all" (SUMMARY_TARGETS), "end_pose" (first 4), "heading_class"
    init_from: str | None = None  # start from this encoder's weights (fine-tuning); same architecture, or a causal GRU into a Bi-GRU
    backward_init: float = 0.0  # init_from a causal GRU into a Bi-GRU: the weights that read the backward direction start at this times their fresh init (0: zero, z starts at the GRU's)
    freeze: list[str] = field(default_factory=list)  # parameter-name prefixes kept fixed (e.g. backbone, head.fc1)
    heading_grad: float = 0.0  # share of the heading slot's gradient let through to h-bar (0: stop-gradient)
    distill_from: str | None = None  # a frozen teacher encoder (folder) whose batch neighbourhoods z should copy
    distill_weight: float = 0.0  # >0: add this times losses/distill.py's KL to the teacher (needs distill_from)
    route_weight: float = 0.0  # >0: add this times the KL to the batch's route neighbourhoods (DTW; features/route.py)
    route_sigma: float = 0.1  # metres: the route teacher's logits are -DTW / route_sigma
    motion_noise: list[str] = field(default_factory=list)  # motion models (bitnav.data.robot presets) for noisy executions
    motion_noise_levels: list[float] = field(default_factory=lambda: [1.0, 1.0])  # each execution's noise scaled by U(lo, hi)
    motion_noise_share: float = 0.5  # share of a batch's trajectories executed with noise (motion_noise only)
    motion_noise_add: bool = False  # False: those trajectories are read from their measured poses; True: the noisy copies join their groups beside them
    threads: int | None = None  # torch threads per process (default: torch's choice)
    device: str = "auto"  # cpu, cuda, cuda:N or auto (CUDA when there is a GPU)
    impl: str = "auto"  # the recurrence: auto (measured on the first batch, models/autotune.py), scan or nn
    checkpoint_every: int = 200  # optimiser steps between resumable checkpoints
    keep_checkpoints: int = 2
    log_every: int = 20
    val_every: int = 1  # epochs between validations
    val_max_groups: int | None = None  # validate on the first N groups only (faster)
    val_cross_source: list[str] = field(default_factory=list)  # follower settings also scored at every validation (cross-source top-1 on val_unseen)
    vlnce: str | None = None  # VLN-CE folder of val_cross_source (default: $BITNAV_DATA, else ../shared/data/r2r_vlnce_v1-3)
    select_metric: str = "recall@9"  # best checkpoint by this validation figure (higher is better)
    patience: int | None = None  # stop once this many validations in a row have not beaten the best (until it stops rising)
    max_steps: int | None = None  # stop after this many optimiser steps in all (budget runs, tests)
    progress: bool = True

    def __post_init__(self):
        if isinstance(self.encoder, dict):
            self.encoder = EncoderConfig.from_dict(self.encoder)
        if not isinstance(self.encoder, EncoderConfig):
            raise InputError(f"training option encoder: expected a mapping of encoder options, got {self.encoder!r}")
        self._check_types()
        self._check_numbers()
        check_impl_choice(self.impl)
        if self.optimizer not in ("adamw", "adam", "sgd"):
            raise InputError(f"unknown optimizer {self.optimizer!r} (choose adamw, adam or sgd)")
        if self.schedule not in ("cosine", "constant"):
            raise InputError(f"unknown schedule {self.schedule!r} (choose cosine or constant)")
        if self.summary_targets not in SUMMARY_TARGET_SETS:
            raise InputError(f"unknown summary_targets {self.summary_targets!r} (choose {', '.join(SUMMARY_TARGET_SETS)})")
        if self.summary_weight and self.encoder.feature_set not in ("7d", "7d_cmd"):
            raise InputError("summary_weight needs the 7d or 7d_cmd feature set (its targets are read from the 7-D features)")
        if self.heading_grad and not self.encoder.heading_dims:
            raise InputError("training option heading_grad is for an encoder with a heading slot (encoder option heading_dims)")
        if self.encoder.heading_dims and not (self.summary_weight and self.summary_targets == "heading_class"):
            raise InputError("encoder option heading_dims needs summary_targets heading_class and summary_weight > 0: "
                             "the end-heading read-out is what trains the slot")
        if self.encoder.heading_dims not in (0, HEADING_CLASSES):
            raise InputError(f"encoder option heading_dims is {self.encoder.heading_dims}; training needs "
                             f"{HEADING_CLASSES}, one dimension per end-heading class (the slot holds their scores)")
        if self.groups_per_batch < 2:
            raise InputError("groups_per_batch must be at least 2: negatives come from other groups")
        if self.backward_init and not self.init_from:
            raise InputError("training option backward_init needs init_from (a causal GRU the Bi-GRU starts from)")
        if self.route_weight and self.encoder.feature_set not in ("7d", "7d_cmd"):
            raise InputError("route_weight needs the 7d or 7d_cmd feature set (the routes are read from its positions)")
        if not isinstance(self.val_cross_source, list) or not all(isinstance(p, str) for p in self.val_cross_source):
            raise InputError(f"training option val_cross_source: expected a list of follower settings, got "
                             f"{self.val_cross_source!r}")
        for policy in self.val_cross_source:
            parse_policy(policy)  # an unknown setting fails before the run folder is made
        if not isinstance(self.motion_noise, list) or not all(isinstance(p, str) for p in self.motion_noise):
            raise InputError(f"training option motion_noise: expected a list of motion model names, got {self.motion_noise!r}")
        self.noise()  # unknown presets and bad levels fail here, by name
        if bool(self.distill_weight) != bool(self.distill_from):
            raise InputError("training options distill_from and distill_weight go together: a teacher encoder "
                             "folder and a weight > 0")

    def _check_types(self) -> None:
        """Paths, names and switches: a YAML file can hold any type in any field."""
        for name in ("data", "out", "optimizer", "schedule", "select_metric", "device", "impl"):
            check_type("training", name, getattr(self, name), str)
        for name in ("val", "init_from", "distill_from", "vlnce"):
            check_type("training", name, getattr(self, name), str, optional=True)
        for name in ("bf16", "progress", "motion_noise_add"):
            check_type("training", name, getattr(self, name), bool)
        if not isinstance(self.freeze, list) or not all(isinstance(p, str) and p for p in self.freeze):
            raise InputError(f"training option freeze: expected a list of parameter-name prefixes, got {self.freeze!r}")

    def _check_numbers(self) -> None:
        """Every count and rate by type and range, so a bad value fails here by name and
        not as a traceback in the optimiser, or as a run that trains to NaN (tau 0)."""
        for name in ("epochs", "groups_per_batch", "accum_steps", "length_buckets", "checkpoint_every",
                     "keep_checkpoints", "log_every", "val_every"):
            check_int("training", name, getattr(self, name), low=1)
        for name in ("threads", "val_max_groups", "max_steps", "patience"):
            check_int("training", name, getattr(self, name), low=1, optional=True)
        check_int("training", "warmup_steps", self.warmup_steps, low=0)
        check_int("training", "seed", self.seed, low=0)  # numpy refuses negative seeds
        for name in ("lr", "tau"):
            check_float("training", name, getattr(self, name), low=0, low_open=True)
        for name in ("weight_decay", "grad_clip", "summary_weight", "distill_weight", "backward_init", "route_weight"):
            check_float("training", name, getattr(self, name), low=0)
        check_float("training", "route_sigma", self.route_sigma, low=0, low_open=True)
        for name in ("momentum", "min_lr_ratio", "hard_negative_ratio", "heading_grad", "motion_noise_share"):
            check_float("training", name, getattr(self, name), low=0, high=1)

    def noise(self) -> NoisyExecutions | None:
        """The noisy executions of ``motion_noise`` (None without it)."""
        if not self.motion_noise:
            return None
        lv = self.motion_noise_levels
        if not (isinstance(lv, list) and len(lv) == 2 and all(isinstance(v, (int, float)) for v in lv)):
            raise InputError(f"training option motion_noise_levels: expected [lo, hi], got {lv!r}")
        return NoisyExecutions(tuple(self.motion_noise), (float(lv[0]), float(lv[1])))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["encoder"] = self.encoder.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        return from_known_keys(cls, d, "training")


def load_yaml(path: str | Path) -> dict:
    """Options from a YAML file (a mapping; ``encoder`` may be a nested mapping)."""
    path = Path(path)
    try:
        d = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text (expected a YAML file)") from None
    except yaml.YAMLError as e:
        raise InputError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(d, dict):
        raise InputError(f"{path}: expected a mapping of option: value")
    return d


def pop_encoder_options(d: dict, where: str = "config") -> dict:
    """Remove and return the ``encoder`` mapping of options ``d`` (empty if absent);
    anything but a mapping is refused naming ``where``."""
    enc = d.pop("encoder", None)
    if enc is None:
        return {}
    if not isinstance(enc, dict):
        raise InputError(f"{where}: training option encoder: expected a mapping of encoder options, got {enc!r}")
    return dict(enc)
