"""The one training skeleton behind encoder training, alignment and the navigator.

A driver builds its model, optimiser and data, then hands :func:`run_loop` two functions:
``step(global_step) -> {"loss": float, ...}`` (one optimiser step, gradients averaged over
ranks inside it) and ``validate() -> {metric: float}``. The loop owns what the drivers
share: the run folder, resumption from ``checkpoints/latest.json``, the learning-rate
schedule, the loss EMA and progress bar, ``metrics.jsonl`` / ``train.log`` / TensorBoard,
periodic atomic checkpoints, validation and keeping the best checkpoint, and a guard that
stops on a non-finite loss with the last good ``best/`` left in place.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import torch
from tqdm.auto import tqdm

from ..errors import InputError
from ..io import write_json
from .checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from .distributed import barrier, init_from_env

log = logging.getLogger(__name__)


class TrainingDiverged(InputError):
    """The loss became NaN or infinite; the message says at which step and what to change."""


def lr_at(step: int, total: int, lr: float, warmup_steps: int, schedule: str = "cosine",
          min_lr_ratio: float = 0.05) -> float:
    """Linear warm-up to ``lr``, then constant or cosine down to ``min_lr_ratio * lr``."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    if schedule == "constant":
        return lr
    t = min(1.0, (step - warmup_steps) / max(1, total - warmup_steps))
    return lr * (min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


class RunLogger:
    """metrics.jsonl, train.log and TensorBoard events in the run folder (rank 0 only).

    A context manager: the log handler it adds to the ``bitnav`` logger and the files it
    opens are closed on leaving, also when the run fails.
    """

    def __init__(self, run_dir: Path, enabled: bool):
        self.run_dir, self.enabled = Path(run_dir), enabled
        self.tb = self.metrics = self.handler = None

    def __enter__(self) -> "RunLogger":
        if not self.enabled:
            return self
        self.metrics = open(self.run_dir / "metrics.jsonl", "a")
        self.handler = logging.FileHandler(self.run_dir / "train.log")
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        logging.getLogger("bitnav").addHandler(self.handler)
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(self.run_dir / "tensorboard"))
        except ImportError:  # tensorboard is an optional extra
            log.info("tensorboard not installed; metrics go to metrics.jsonl only")
        return self

    def __exit__(self, *exc) -> None:
        if self.handler is not None:
            logging.getLogger("bitnav").removeHandler(self.handler)
            self.handler.close()
        if self.metrics is not None:
            self.metrics.close()
        if self.tb is not None:
            self.tb.close()
        self.tb = self.metrics = self.handler = None

    def write(self, row: dict) -> None:
        if self.metrics is None:
            return
        self.metrics.write(json.dumps(row) + "\n")
        self.metrics.flush()
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self.tb.add_scalar(f"{row.get('split', 'train')}/{k}", v, row["step"])


# ---------------------------------------------------------------------------- run folders

def _holds_a_run(run_dir: Path) -> bool:
    return any((run_dir / n).exists() for n in ("config.json", "checkpoints", "metrics.jsonl", "best",
                                                "results.json"))


@contextlib.contextmanager
def run_folder(out: str | Path, resume: bool, force: bool = False, threads: int | None = None,
               section: str | None = None, config: dict | None = None, resumable: set[str] = frozenset(),
               defaults: dict | None = None) -> Iterator[tuple[int, int, Path]]:
    """Claim the run folder for one run; yields ``(rank, world_size, run_dir)``.

    A fresh run refuses a folder that holds another run unless ``force`` (which clears
    it); ``resume`` needs one, and with ``section`` and ``config`` its stored configuration
    must equal ``config`` but for the ``resumable`` keys (keys it lacks count as their
    ``defaults``). If the run fails before its first
    checkpoint, the folder it created is removed again, so a failed start leaves nothing behind.
    """
    rank, world = init_from_env()
    if threads:
        torch.set_num_threads(threads)
    run_dir = Path(out)
    main = rank == 0
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"{run_dir}: the run folder is a file")
    existed = run_dir.exists()
    if resume and not (run_dir / "config.json").exists():
        raise InputError(f"{run_dir}: not a run folder (no config.json); nothing to resume")
    if resume and section is not None:
        check_resume_config(run_dir, section, config or {}, set(resumable), defaults)
    if not resume and existed and _holds_a_run(run_dir):
        if not force:
            raise InputError(f"{run_dir}: holds another run; --resume {run_dir} continues it, --force replaces it")
        if main:
            shutil.rmtree(run_dir)
        barrier()
        existed = False
    if main:
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"{run_dir}: cannot create the run folder ({e.strerror})") from None
    barrier()
    try:
        yield rank, world, run_dir
    except BaseException:
        if main and not existed and latest_checkpoint_or_none(run_dir) is None:
            shutil.rmtree(run_dir, ignore_errors=True)
        raise


def latest_checkpoint_or_none(run_dir: Path) -> Path | None:
    try:
        return latest_checkpoint(run_dir)
    except InputError:
        return None


def check_resume_config(run_dir: Path, section: str, config: dict, may_change: set[str],
                        defaults: dict | None = None) -> None:
    """A resumed run must have the stored configuration, but for ``may_change`` keys.

    A key the stored configuration lacks (an option added to the project after the run
    started) counts as its value in ``defaults``: the run can go on if the new option is at
    its default, which is how the run behaved. ``out`` is where the run is now, not part of
    what it is (a copied run folder resumes in the copy).
    """
    may_change = set(may_change) | {"out"}
    stored = json.loads((run_dir / "config.json").read_text()).get(section)
    if stored is None:
        raise InputError(f"{run_dir}/config.json: no {section!r} configuration; not a run of this kind")
    stored = _with_defaults(stored, defaults or {})
    a = {k: v for k, v in stored.items() if k not in may_change}
    b = {k: v for k, v in config.items() if k not in may_change}
    if json.loads(json.dumps(a)) != json.loads(json.dumps(b)):
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise InputError(f"{run_dir}: --resume with another configuration (differs in {', '.join(diff)})")


def _with_defaults(stored: dict, defaults: dict) -> dict:
    out = dict(stored)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = _with_defaults(out[k], v)
    return out


# ---------------------------------------------------------------------------- the loop

@dataclass
class LoopSettings:
    total_steps: int
    log_every: int = 20
    checkpoint_every: int = 200
    keep_checkpoints: int = 2
    select_metric: str = "loss"  # validation figure that picks best/ (higher is better)
    progress: bool = True
    desc: str = "train"


def run_loop(run_dir: Path, main_proc: bool, module: torch.nn.Module, optimizer: torch.optim.Optimizer,
             settings: LoopSettings, config: dict, step: Callable[[int], dict],
             lr: Callable[[int], float], validate: Callable[[], dict] | None,
             save_best: Callable[[dict, int], None], resume: bool = False,
             validate_at: Callable[[int], bool] = lambda s: False,
             checkpoint_at: Callable[[int], bool] = lambda s: False,
             row_extra: Callable[[int], dict] = lambda s: {},
             interrupt_after: int | None = None) -> dict:
    """Run optimiser steps ``global_step .. settings.total_steps`` and return the trainer state.

    Args:
        module: what the checkpoints hold (the trained module: encoder, projector).
        config: the driver's config dict, stored in every checkpoint.
        step: one optimiser step at ``global_step``; returns at least ``loss`` (a float,
            averaged over ranks).
        lr: learning rate at a step; set on every parameter group before ``step``.
        validate: validation figures; ``save_best(figures)`` is called when
            ``figures[select_metric]`` beats the best so far. ``validate`` runs where
            ``validate_at(step)`` is true and after the last step; without it ``save_best({})``
            is called once at the end.
        checkpoint_at: extra checkpoint points besides every ``checkpoint_every`` steps and the end.
        interrupt_after: stop after that many steps as if killed right after a checkpoint (tests).
    Returns:
        the trainer state: ``global_step``, ``best``, ``best_step``, ``train_seconds``,
        ``interrupted``.
    """
    state = {"global_step": 0, "best": None, "best_step": None, "train_seconds": 0.0}
    if resume:
        ck = latest_checkpoint(run_dir)
        if ck is None:
            raise InputError(f"{run_dir}: nothing to resume (no checkpoints/latest.json)")
        state.update(load_checkpoint(ck, module, optimizer)["trainer"])
        log.info("resumed from %s (step %d)", ck, state["global_step"])
    total = settings.total_steps
    key = settings.select_metric

    def checkpoint():
        if main_proc:
            save_checkpoint(run_dir, module, optimizer, state, config, settings.keep_checkpoints)
        barrier()

    def run_validation():
        t0 = time.perf_counter()
        figures = validate()
        module.train()
        logger.write({"split": "val", "step": state["global_step"], **row_extra(state["global_step"]),
                      **{k: v for k, v in figures.items() if isinstance(v, (int, float))},
                      "val_seconds": time.perf_counter() - t0})
        log.info("val step %d: %s", state["global_step"],
                 ", ".join(f"{k} {v:.4f}" for k, v in figures.items() if isinstance(v, float)))
        if state["best"] is None or figures[key] > state["best"][key]:
            state["best"] = {k: v for k, v in figures.items() if isinstance(v, (int, float))}
            state["best_step"] = state["global_step"]
            if main_proc:
                save_best(figures, state["global_step"])

    state["interrupted"] = False
    with RunLogger(run_dir, main_proc) as logger:
        bar = tqdm(total=total, initial=state["global_step"], desc=settings.desc, unit="step",
                   disable=not (settings.progress and main_proc), dynamic_ncols=True)
        running = None
        while state["global_step"] < total:
            s = state["global_step"]
            t0 = time.perf_counter()
            rate = lr(s)
            for g in optimizer.param_groups:
                g["lr"] = rate
            module.train()
            out = step(s)
            loss = float(out["loss"])
            if not math.isfinite(loss):
                bar.close()
                kept = f"best/ keeps step {state['best_step']}" if state["best_step"] is not None else "no best/ was saved"
                raise TrainingDiverged(f"{run_dir}: the loss became {loss} at step {s + 1}; stopped ({kept}). "
                                       "Lower the learning rate or raise the temperature.")
            state["global_step"] = s + 1
            state["train_seconds"] += time.perf_counter() - t0
            running = loss if running is None else 0.95 * running + 0.05 * loss
            bar.set_postfix(loss=f"{running:.4f}", lr=f"{rate:.2e}")
            bar.update(1)
            done = state["global_step"]
            if done % settings.log_every == 0:
                logger.write({"split": "train", "step": done, **row_extra(done), "loss_ema": running, "lr": rate,
                              **{k: float(v) for k, v in out.items()}, "step_seconds": time.perf_counter() - t0})
            last = done == total
            if validate is not None and (validate_at(done) or last):
                run_validation()
            if done % settings.checkpoint_every == 0 or checkpoint_at(done) or last:
                checkpoint()
            if interrupt_after is not None and done >= interrupt_after and not last:
                checkpoint()
                state["interrupted"] = True
                break
        bar.close()
        if validate is None and not state["interrupted"] and main_proc:
            save_best({}, state["global_step"])
    barrier()
    return state


def write_config(run_dir: Path, main_proc: bool, payload: dict) -> None:
    if main_proc:
        write_json(run_dir / "config.json", payload)
