"""The encoder training loop: group batches, multi-positive InfoNCE, resumable checkpoints."""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..errors import InputError
from ..evaluation.encoder_eval import evaluate_encoder
from ..io import write_json
from ..losses.infonce import multi_positive_infonce
from ..models.encoder import TrajectoryEncoder, count_parameters
from .checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from .config import TrainConfig
from .dataset import FeatureTable
from .distributed import average_gradients, barrier, mean_scalar, setup_run
from .sampler import GroupBatchSampler

log = logging.getLogger(__name__)


def build_optimizer(cfg: TrainConfig, params) -> torch.optim.Optimizer:
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)


def lr_at(cfg: TrainConfig, step: int, total: int) -> float:
    """Linear warm-up to ``lr``, then constant or cosine down to ``min_lr_ratio * lr``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return cfg.lr
    t = min(1.0, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


class RunLogger:
    """metrics.jsonl, train.log and TensorBoard events in the run folder (rank 0 only)."""

    def __init__(self, run_dir: Path, enabled: bool):
        self.enabled = enabled
        self.tb = None
        if not enabled:
            return
        self.metrics = open(run_dir / "metrics.jsonl", "a")
        handler = logging.FileHandler(run_dir / "train.log")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        logging.getLogger("bitnav").addHandler(handler)
        self.handler = handler
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(run_dir / "tensorboard"))
        except ImportError:  # tensorboard is an optional extra
            log.info("tensorboard not installed; metrics go to metrics.jsonl only")

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        self.metrics.write(json.dumps(row) + "\n")
        self.metrics.flush()
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self.tb.add_scalar(f"{row.get('split', 'train')}/{k}", v, row["step"])

    def close(self) -> None:
        if self.enabled:
            self.metrics.close()
            logging.getLogger("bitnav").removeHandler(self.handler)
            if self.tb is not None:
                self.tb.close()


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def train(cfg: TrainConfig, resume: bool = False, interrupt_after: int | None = None) -> dict:
    """Train an encoder; return the final summary (also written to ``out/results.json``).

    With ``resume=True`` the run continues from ``out/checkpoints/latest.json`` and, since
    batches are drawn from (seed, epoch) and the model has no other randomness, reaches
    the same weights as an uninterrupted run. ``interrupt_after`` stops the loop after
    that many optimiser steps as if the process had been killed right after a checkpoint
    (for tests of resumption; the schedule does not change).
    """
    rank, world, run_dir = setup_run(cfg.out, cfg.threads)
    main_proc = rank == 0
    _seed_everything(cfg.seed)
    model = TrajectoryEncoder(cfg.encoder)
    opt = build_optimizer(cfg, model.parameters())
    kin = model.kinematics
    train_ft = FeatureTable.from_file(cfg.data, cfg.encoder.feature_set, kin)
    val_table = FeatureTable.from_file(cfg.val, cfg.encoder.feature_set, kin, cfg.val_max_groups).table if cfg.val else None
    sampler = GroupBatchSampler(train_ft.group_id, cfg.groups_per_batch, seed=cfg.seed, rank=rank,
                                world_size=world, lengths=train_ft.lengths, length_buckets=cfg.length_buckets)
    steps_per_epoch = len(sampler) // cfg.accum_steps
    if steps_per_epoch == 0:
        raise InputError(f"{cfg.data}: too few groups for one optimiser step "
                         f"({len(sampler.members)} groups, {cfg.groups_per_batch * world * cfg.accum_steps} needed)")
    total_steps = steps_per_epoch * cfg.epochs
    if cfg.max_steps is not None:
        total_steps = min(total_steps, cfg.max_steps)

    state = {"epoch": 0, "step_in_epoch": 0, "global_step": 0, "best": None, "best_epoch": None,
             "train_seconds": 0.0}
    if resume:
        ck = latest_checkpoint(run_dir)
        if ck is None:
            raise InputError(f"{run_dir}: nothing to resume (no checkpoints/latest.json)")
        state = load_checkpoint(ck, model, opt)["trainer"]
        log.info("resumed from %s (epoch %d, step %d)", ck, state["epoch"], state["global_step"])
    if main_proc:
        write_json(run_dir / "config.json", {"train": cfg.to_dict(), "world_size": world,
                                             "parameters": count_parameters(model)})
    logger = RunLogger(run_dir, main_proc)
    log.info("training %s/%s: %d trajectories, %d groups, %d steps/epoch, %d parameters, world %d",
             cfg.encoder.arch, cfg.encoder.feature_set, len(train_ft), len(sampler.members),
             steps_per_epoch, count_parameters(model), world)

    def checkpoint():
        if main_proc:
            save_checkpoint(run_dir, model, opt, state, cfg.to_dict(), cfg.keep_checkpoints)
        barrier()

    stop = False
    while state["epoch"] < cfg.epochs and not stop:
        epoch = state["epoch"]
        sampler.set_epoch(epoch)
        batches = list(sampler.batches())
        model.train()
        bar = tqdm(total=steps_per_epoch, initial=state["step_in_epoch"], desc=f"epoch {epoch + 1}/{cfg.epochs}",
                   unit="step", disable=not (cfg.progress and main_proc), dynamic_ncols=True)
        running, t_epoch = None, time.perf_counter()
        for s in range(state["step_in_epoch"], steps_per_epoch):
            if state["global_step"] >= total_steps:
                stop = True
                break
            t0 = time.perf_counter()
            lr = lr_at(cfg, state["global_step"], total_steps)
            for g in opt.param_groups:
                g["lr"] = lr
            opt.zero_grad(set_to_none=True)
            loss_sum = 0.0
            for micro in batches[s * cfg.accum_steps:(s + 1) * cfg.accum_steps]:
                x, lengths, y = train_ft.batch(micro)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                    z = model(x, lengths).z
                loss = multi_positive_infonce(z.float(), y, cfg.tau)["loss"] / cfg.accum_steps
                loss.backward()
                loss_sum += float(loss.detach())
            average_gradients(model.parameters())
            grad_norm = (float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
                         if cfg.grad_clip > 0 else float("nan"))
            opt.step()
            state["global_step"] += 1
            state["step_in_epoch"] = s + 1
            state["train_seconds"] += time.perf_counter() - t0
            loss_val = mean_scalar(loss_sum)
            running = loss_val if running is None else 0.95 * running + 0.05 * loss_val
            bar.set_postfix(loss=f"{running:.4f}", lr=f"{lr:.2e}")
            bar.update(1)
            if state["global_step"] % cfg.log_every == 0:
                logger.write({"split": "train", "step": state["global_step"], "epoch": epoch + s / steps_per_epoch,
                              "loss": loss_val, "loss_ema": running, "lr": lr, "grad_norm": grad_norm,
                              "step_seconds": time.perf_counter() - t0})
            if state["global_step"] % cfg.checkpoint_every == 0:
                checkpoint()
            if interrupt_after is not None and state["global_step"] >= interrupt_after:
                checkpoint()
                logger.close()
                return {"run": str(run_dir), "global_step": state["global_step"], "interrupted": True}
        bar.close()
        if state["step_in_epoch"] >= steps_per_epoch:
            state["epoch"] += 1
            state["step_in_epoch"] = 0
            log.info("epoch %d done in %.0f s, loss %.4f", epoch + 1, time.perf_counter() - t_epoch, running or float("nan"))
            if val_table is not None and (state["epoch"] % cfg.val_every == 0 or state["epoch"] == cfg.epochs):
                _validate(model, val_table, cfg, state, logger, run_dir, main_proc)
        if state["global_step"] >= total_steps:
            stop = True
        checkpoint()
    if val_table is not None and state["best"] is None:  # a budget run that ended mid-epoch
        _validate(model, val_table, cfg, state, logger, run_dir, main_proc)
    if val_table is None and main_proc:
        model.save_pretrained(run_dir / "best", extra={"train": cfg.to_dict(), "step": state["global_step"]})
    logger.close()
    summary = {"run": str(run_dir), "global_step": state["global_step"], "epochs_done": state["epoch"],
               "best": state["best"], "best_epoch": state["best_epoch"],
               "train_seconds": round(state["train_seconds"], 1), "config": cfg.to_dict()}
    if main_proc:
        write_json(run_dir / "results.json", summary)
    barrier()
    return summary


def _validate(model, val_table, cfg: TrainConfig, state: dict, logger: RunLogger, run_dir: Path, main_proc: bool):
    t0 = time.perf_counter()
    metrics = evaluate_encoder(model, val_table, cfg.tau, cfg.groups_per_batch)
    model.train()
    row = {"split": "val", "step": state["global_step"], "epoch": state["epoch"],
           **{k: v for k, v in metrics.items() if isinstance(v, (int, float))},
           "val_seconds": time.perf_counter() - t0}
    logger.write(row)
    log.info("val epoch %d: infonce %.4f recall@1 %.4f recall@5 %.4f recall@9 %.4f",
             state["epoch"], metrics["infonce"], metrics["recall@1"], metrics["recall@5"], metrics["recall@9"])
    score = metrics[cfg.select_metric]
    if state["best"] is None or score > state["best"][cfg.select_metric]:
        state["best"] = {k: v for k, v in metrics.items() if isinstance(v, (int, float))}
        state["best_epoch"] = state["epoch"]
        if main_proc:
            model.save_pretrained(run_dir / "best", extra={"train": cfg.to_dict(), "step": state["global_step"],
                                                           "val": state["best"]})
