"""Alignment training (Sec. III-E / IV-C): only the projector learns.

Training examples pair a trajectory with a query and its exact answer. Trajectories come
from two pools: R2R groups (optionally cut to a random prefix, since the memory is read
mid-episode) and random trajectories drawn like the evaluation protocol (lengths 20-124,
uniform actions) with another seed. The frozen encoder embeds every pool trajectory once,
up front; each step then runs projector -> language model -> loss on the answer tokens.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..bridge.alignment import TrajectoryLM
from ..bridge.backends import load_language_model
from ..bridge.projector import projector_for
from ..bridge.prompts import user_text
from ..configs import from_known_keys
from ..data.groups import read_groups
from ..data.procedural import random_trajectories
from ..errors import InputError
from ..evaluation.qa import evaluate_qa
from ..io import write_json
from ..models.encoder import WEIGHTS_NAME, TrajectoryEncoder, resolve_checkpoint
from ..queries import QUERIES, answers
from .distributed import average_gradients, barrier, mean_scalar, sum_scalar
from .runner import LoopSettings, check_resume_config, lr_at, run_folder, run_loop, write_config

log = logging.getLogger(__name__)


@dataclass
class AlignConfig:
    checkpoint: str = ""  # the frozen encoder (run folder or saved encoder)
    lm: str = "smollm2"  # --lm spec (see bitnav.bridge.backends)
    out: str = "runs/align"
    projector_input: str = "pooled"  # z | hidden | pooled
    projector_hidden: int = 1024
    queries: tuple[str, ...] = tuple(QUERIES)
    train_groups: str | None = None  # R2R group file for the trajectory pool
    group_prefix_prob: float = 0.5  # chance that a group trajectory is cut to a random prefix
    random_trajectories: int = 20000
    random_seed: int = 1000  # the evaluation set uses seed 0
    steps: int = 1500
    batch_size: int = 16  # examples per process per step
    lr: float = 1e-3
    weight_decay: float = 0.0
    schedule: str = "cosine"
    warmup_steps: int = 50
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    bf16: bool = True  # bfloat16 autocast through the language model
    seed: int = 0
    val_trajectories: int = 120
    val_every: int = 250
    checkpoint_every: int = 50
    keep_checkpoints: int = 2
    log_every: int = 10
    threads: int | None = None
    progress: bool = True

    def __post_init__(self):
        self.queries = tuple(self.queries)
        unknown = [q for q in self.queries if q not in QUERIES]
        if unknown:
            raise InputError(f"unknown query {unknown[0]!r} (choose from {', '.join(QUERIES)})")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["queries"] = list(self.queries)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "AlignConfig":
        return from_known_keys(cls, d, "alignment")


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def trajectory_pool(cfg: AlignConfig) -> list[np.ndarray]:
    """Random trajectories plus (prefixes of) the group trajectories, deterministic."""
    pool = random_trajectories(cfg.random_trajectories, cfg.random_seed) if cfg.random_trajectories else []
    if cfg.train_groups:
        rng = np.random.default_rng([cfg.seed, 17])
        for a in read_groups(cfg.train_groups).actions:
            a = a[:-1] if len(a) > 1 and a[-1] == 0 else a  # the question comes before STOP
            if rng.random() < cfg.group_prefix_prob and len(a) > 10:
                a = a[: int(rng.integers(10, len(a) + 1))]
            pool.append(a)
    if not pool:
        raise InputError("the alignment pool is empty: give --train-groups or --random-trajectories > 0")
    return pool


def build_model(cfg: AlignConfig, projector=None) -> TrajectoryLM:
    encoder = TrajectoryEncoder.from_pretrained(cfg.checkpoint)
    lm = load_language_model(cfg.lm)
    sha = file_sha256(resolve_checkpoint(cfg.checkpoint) / WEIGHTS_NAME)
    if projector is None:
        torch.manual_seed(cfg.seed)
        projector = projector_for(encoder.config, cfg.projector_input, lm.hidden_size, lm.name,
                                  cfg.projector_hidden, encoder_sha256=sha)
    elif projector.config.encoder_sha256 and projector.config.encoder_sha256 != sha:
        raise InputError("projector was trained on a different encoder checkpoint (weights digest differs)")
    return TrajectoryLM(encoder, projector, lm)


RESUMABLE = {"steps", "threads", "progress", "val_every"}


def align(cfg: AlignConfig, resume: bool = False, force: bool = False) -> dict:
    """Train the projector; returns the summary written to ``out/results.json``."""
    with run_folder(cfg.out, resume, force, cfg.threads) as (rank, world, run_dir):
        return _align(cfg, resume, rank, world, run_dir)


def _align(cfg: AlignConfig, resume: bool, rank: int, world: int, run_dir: Path) -> dict:
    main_proc = rank == 0
    if resume:
        check_resume_config(run_dir, "align", cfg.to_dict(), RESUMABLE)
    tlm = build_model(cfg)
    proj = tlm.projector
    opt = torch.optim.AdamW(proj.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    write_config(run_dir, main_proc, {"align": cfg.to_dict(), "world_size": world,
                                      "projector": proj.config.to_dict(),
                                      "projector_parameters": proj.num_parameters()})
    t0 = time.perf_counter()
    pool = trajectory_pool(cfg)
    feats = tlm.encoder_inputs_batched(pool)  # (N, in_dim)
    if not resume:  # mu, sigma of the projector's input standardisation; resumed runs load them
        proj.set_input_statistics(feats)
    targets = {q: answers(q, pool)[0] for q in cfg.queries}
    val = random_trajectories(cfg.val_trajectories, cfg.random_seed + 1) if cfg.val_trajectories else []
    log.info("alignment pool: %d trajectories embedded in %.0f s; projector %d parameters (%s input)",
             len(pool), time.perf_counter() - t0, proj.num_parameters(), proj.config.input)

    def step(global_step: int) -> dict:
        rng = np.random.default_rng([cfg.seed, global_step])  # the global batch of this step
        n = cfg.batch_size * world
        mine = slice(rank * cfg.batch_size, (rank + 1) * cfg.batch_size)
        idx = rng.integers(0, len(pool), size=n)[mine]
        qs = rng.choice(list(cfg.queries), size=n)[mine]
        prompts = [tlm.format_prompt(user_text("bite", QUERIES[q].question, actions=pool[i])) for q, i in zip(qs, idx)]
        # each rank's mean over its answer tokens, re-weighted so that the averaged gradient is
        # the gradient of the mean over all answer tokens of the global batch (= one process)
        scale = lambda n: n * world / sum_scalar(n)  # noqa: E731
        loss = tlm.train_step(opt, prompts, [targets[q][i] for q, i in zip(qs, idx)],
                              encoder_inputs=feats[torch.as_tensor(idx)], autocast_bf16=cfg.bf16,
                              grad_clip=cfg.grad_clip, before_step=average_gradients, loss_scale=scale)
        return {"loss": mean_scalar(loss)}

    def validate() -> dict:
        res = evaluate_qa(tlm, val, cfg.queries, setups=("bite",), progress=False, bf16=cfg.bf16)["accuracy"]["bite"]
        acc = {q: r["overall"] for q, r in res.items()}
        acc["mean"] = float(np.mean(list(acc.values())))
        return acc

    def save_best(figures: dict, done: int) -> None:
        proj.save_pretrained(run_dir / "best", extra={"align": cfg.to_dict(), "step": done,
                                                      **({"val": figures} if figures else {})})

    settings = LoopSettings(cfg.steps, cfg.log_every, cfg.checkpoint_every, cfg.keep_checkpoints, "mean",
                            cfg.progress, "align")
    state = run_loop(run_dir, main_proc, proj, opt, settings, cfg.to_dict(), step,
                     lambda s: lr_at(s, cfg.steps, cfg.lr, cfg.warmup_steps, cfg.schedule, cfg.min_lr_ratio),
                     validate if val else None, save_best, resume,
                     validate_at=lambda done: done % cfg.val_every == 0)
    summary = {"run": str(run_dir), "global_step": state["global_step"], "best": state["best"],
               "best_step": state["best_step"], "train_seconds": round(state["train_seconds"], 1),
               "projector_parameters": proj.num_parameters(), "config": cfg.to_dict()}
    if main_proc:
        write_json(run_dir / "results.json", summary)
    barrier()
    return summary
