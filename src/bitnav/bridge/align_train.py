"""Alignment training (Sec. III-E / IV-C): only the projector learns.

Training examples pair a trajectory with a query and its exact answer. Trajectories come
from two pools: R2R groups (optionally cut to a random prefix, since the memory is read
mid-episode) and random trajectories drawn like the evaluation protocol (lengths 20-124,
uniform actions) with another seed. The frozen encoder embeds every pool trajectory once,
up front; each step then runs projector -> language model -> loss on the answer tokens.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..configs import from_known_keys
from ..data.groups import read_groups
from ..errors import InputError
from ..evaluation.probes import random_trajectories
from ..evaluation.qa import evaluate_qa
from ..evaluation.queries import QUERIES, answers
from ..io import write_json
from ..models.encoder import WEIGHTS_NAME, TrajectoryEncoder, resolve_checkpoint
from ..training.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from ..training.distributed import average_gradients, barrier, mean_scalar, setup_run
from ..training.loop import RunLogger, lr_at
from .alignment import TrajectoryLM
from .backends import load_language_model
from .projector import projector_for
from .prompts import user_text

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


def align(cfg: AlignConfig, resume: bool = False) -> dict:
    """Train the projector; returns the summary written to ``out/results.json``."""
    rank, world, run_dir = setup_run(cfg.out, cfg.threads)
    main_proc = rank == 0
    tlm = build_model(cfg)
    proj = tlm.projector
    opt = torch.optim.AdamW(proj.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    state = {"global_step": 0, "best": None, "best_step": None, "train_seconds": 0.0}
    if resume:
        ck = latest_checkpoint(run_dir)
        if ck is None:
            raise InputError(f"{run_dir}: nothing to resume (no checkpoints/latest.json)")
        state = load_checkpoint(ck, proj, opt)["trainer"]
    if main_proc:
        write_json(run_dir / "config.json", {"align": cfg.to_dict(), "world_size": world,
                                             "projector": proj.config.to_dict(),
                                             "projector_parameters": proj.num_parameters()})
    logger = RunLogger(run_dir, main_proc)
    t0 = time.perf_counter()
    pool = trajectory_pool(cfg)
    feats = tlm.encoder_inputs_batched(pool)  # (N, in_dim)
    if not resume:  # mu, sigma of the projector's input standardisation; resumed runs load them
        proj.set_input_statistics(feats)
    targets = {q: answers(q, pool)[0] for q in cfg.queries}
    val = random_trajectories(cfg.val_trajectories, cfg.random_seed + 1) if cfg.val_trajectories else []
    log.info("alignment pool: %d trajectories embedded in %.0f s; projector %d parameters (%s input)",
             len(pool), time.perf_counter() - t0, proj.num_parameters(), proj.config.input)

    def checkpoint():
        if main_proc:
            save_checkpoint(run_dir, proj, opt, state, cfg.to_dict(), cfg.keep_checkpoints)
        barrier()

    bar = tqdm(total=cfg.steps, initial=state["global_step"], desc="align", unit="step",
               disable=not (cfg.progress and main_proc), dynamic_ncols=True)
    running = None
    while state["global_step"] < cfg.steps:
        step = state["global_step"]
        ts = time.perf_counter()
        rng = np.random.default_rng([cfg.seed, step])  # the global batch of this step
        n = cfg.batch_size * world
        idx = rng.integers(0, len(pool), size=n)[rank * cfg.batch_size:(rank + 1) * cfg.batch_size]
        qs = rng.choice(list(cfg.queries), size=n)[rank * cfg.batch_size:(rank + 1) * cfg.batch_size]
        prompts = [tlm.format_prompt(user_text("bite", QUERIES[q].question, actions=pool[i])) for q, i in zip(qs, idx)]
        answer_text = [targets[q][i] for q, i in zip(qs, idx)]
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, step, cfg.steps)
        proj.train()
        opt.zero_grad(set_to_none=True)
        e = proj(feats[torch.as_tensor(idx)])
        loss = tlm.loss(prompts, answer_text, e, autocast_bf16=cfg.bf16)["loss"]
        loss.backward()
        average_gradients(proj.parameters())
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(proj.parameters(), cfg.grad_clip)
        opt.step()
        state["global_step"] += 1
        state["train_seconds"] += time.perf_counter() - ts
        lv = mean_scalar(float(loss.detach()))
        running = lv if running is None else 0.95 * running + 0.05 * lv
        bar.set_postfix(loss=f"{running:.4f}")
        bar.update(1)
        if state["global_step"] % cfg.log_every == 0:
            logger.write({"split": "train", "step": state["global_step"], "loss": lv, "loss_ema": running,
                          "lr": opt.param_groups[0]["lr"], "step_seconds": time.perf_counter() - ts})
        last = state["global_step"] == cfg.steps
        if val and (state["global_step"] % cfg.val_every == 0 or last):
            _validate(tlm, val, cfg, state, logger, run_dir, main_proc)
        if state["global_step"] % cfg.checkpoint_every == 0 or last:
            checkpoint()
    bar.close()
    if not val and main_proc:
        proj.save_pretrained(run_dir / "best", extra={"align": cfg.to_dict(), "step": state["global_step"]})
    logger.close()
    summary = {"run": str(run_dir), "global_step": state["global_step"], "best": state["best"],
               "best_step": state["best_step"], "train_seconds": round(state["train_seconds"], 1),
               "projector_parameters": proj.num_parameters(), "config": cfg.to_dict()}
    if main_proc:
        write_json(run_dir / "results.json", summary)
    barrier()
    return summary


def _validate(tlm, val, cfg: AlignConfig, state, logger, run_dir: Path, main_proc: bool) -> None:
    res = evaluate_qa(tlm, val, cfg.queries, setups=("bite",), progress=False, bf16=cfg.bf16)["accuracy"]["bite"]
    acc = {q: r["overall"] for q, r in res.items()}
    acc["mean"] = float(np.mean(list(acc.values())))
    logger.write({"split": "val", "step": state["global_step"], **acc})
    log.info("val step %d: %s", state["global_step"], json.dumps({k: round(v, 3) for k, v in acc.items()}))
    if state["best"] is None or acc["mean"] > state["best"]["mean"]:
        state["best"], state["best_step"] = acc, state["global_step"]
        if main_proc:
            tlm.projector.save_pretrained(run_dir / "best", extra={"align": cfg.to_dict(),
                                                                   "step": state["global_step"], "val": acc})
