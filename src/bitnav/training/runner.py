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
import os
import shutil
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import torch
from tqdm.auto import tqdm

from ..errors import InputError, Terminated
from ..io import write_json, write_text
from ..models.device import dist_backend, rank_device, resolve_device
from .checkpoint import latest_checkpoint, load_checkpoint, read_checkpoint_state, save_checkpoint
from .distributed import barrier, init_from_env, sum_scalar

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


class FolderLock:
    """An advisory lock on a run folder: ``fcntl.flock`` on the folder itself, taken before the
    run writes anything and dropped by the kernel when the process ends, however it ends. No
    file is added to the folder. A second writer is refused with one line that names the
    holder's PID (read from ``/proc/locks`` where there is one)."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.fd: int | None = None

    def acquire(self) -> "FolderLock":
        import fcntl

        fd = os.open(self.run_dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = lock_holder(os.fstat(fd))
            os.close(fd)
            raise InputError(f"{self.run_dir}: in use by another bitnav run (PID {holder or 'unknown'}); "
                             "wait for it to end or choose another --out") from None
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # the last descriptor closed drops the flock
            self.fd = None


def lock_holder(st: os.stat_result, locks: str | Path = "/proc/locks") -> int | None:
    """The PID holding a flock on the file of ``st`` (its device and inode), from ``/proc/locks``."""
    want = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        text = Path(locks).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        f = line.split()
        if len(f) >= 6 and f[1] == "FLOCK" and f[5] == want and f[4].isdigit():
            return int(f[4])
    return None


def _clear(run_dir: Path, keep: set[str]) -> None:
    """Remove everything in ``run_dir`` but the names in ``keep``."""
    for p in run_dir.iterdir():
        if p.name in keep:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


@contextlib.contextmanager
def run_folder(out: str | Path, resume: bool, force: bool = False, threads: int | None = None,
               section: str | None = None, config: dict | None = None, resumable: set[str] = frozenset(),
               defaults: dict | None = None) -> Iterator[tuple[int, int, Path]]:
    """Claim the run folder for one run; yields ``(rank, world_size, run_dir)``.

    The run owns the folder while it lives (:class:`FolderLock`, taken before anything else
    is checked or written): a second run into it is refused. A fresh run refuses a folder
    that holds another run unless ``force`` (which clears it); ``resume`` needs one, and with
    ``section`` and ``config`` its stored configuration must equal ``config`` but for the
    ``resumable`` keys (keys it lacks count as their ``defaults``). If a fresh run fails or is
    stopped (SIGINT, SIGTERM) before its first checkpoint, what it created is removed again,
    and only that: the folder is left as the run found it.
    """
    device = resolve_device((config or {}).get("device"))  # before anything is created: a bad name is one line
    rank, world = init_from_env(dist_backend(device))
    if device.type == "cuda":
        torch.cuda.set_device(rank_device(device))
    if threads:
        torch.set_num_threads(threads)
    run_dir = Path(out)
    main = rank == 0
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"{run_dir}: the run folder is a file")
    existed = run_dir.exists()
    lock = FolderLock(run_dir)
    if main:
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            lock.acquire()
        except OSError as e:
            if not existed:
                shutil.rmtree(run_dir, ignore_errors=True)
            raise InputError(f"{run_dir}: cannot create and lock the run folder ({e.strerror})") from None
    before = {p.name for p in run_dir.iterdir()} if existed else set()
    try:
        if resume and not (run_dir / "config.json").exists():
            raise InputError(f"{run_dir}: not a run folder (no config.json); nothing to resume")
        if resume:  # the checkpoint is checked before the config is written again
            ck = latest_checkpoint(run_dir)
            if ck is None:
                raise InputError(f"{run_dir}: nothing to resume (no checkpoints/latest.json); "
                                 "it stopped before its first checkpoint: start it afresh with --force")
            read_checkpoint_state(ck)
        if resume and section is not None:
            check_resume_config(run_dir, section, config or {}, set(resumable), defaults)
        if not resume and existed and _holds_a_run(run_dir):
            if not force:
                raise InputError(f"{run_dir}: holds another run; --resume {run_dir} continues it, --force replaces it")
            if main:
                _clear(run_dir, set())  # the contents: the folder itself stays, and so does the lock on it
            before = set()
        barrier()
        yield rank, world, run_dir
    except BaseException:
        if main and not resume and latest_checkpoint_or_none(run_dir) is None:
            if not existed:
                shutil.rmtree(run_dir, ignore_errors=True)
            else:
                _clear(run_dir, before)
        raise
    finally:
        lock.release()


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
    patience: int | None = None  # stop once this many validations in a row have not beaten the best


@dataclass
class LoopHooks:
    """What a driver plugs into :func:`run_loop`.

    ``step(global_step)`` runs one optimiser step and returns at least ``loss`` (a float,
    averaged over ranks); ``lr(step)`` is set on every parameter group before it.
    ``validate()`` gives validation figures where ``validate_at(done)`` is true and after the
    last step; ``save_best(figures, done)`` is called when ``figures[select_metric]`` beats the
    best so far (without ``validate``: once at the end, with no figures). ``checkpoint_at`` adds
    checkpoint points to every ``checkpoint_every`` steps and the end; ``row_extra`` adds fields
    to each logged row.
    """

    step: Callable[[int], dict]
    lr: Callable[[int], float]
    save_best: Callable[[dict, int], None]
    validate: Callable[[], dict] | None = None
    validate_at: Callable[[int], bool] = lambda s: False
    checkpoint_at: Callable[[int], bool] = lambda s: False
    row_extra: Callable[[int], dict] = lambda s: {}


class StopRequest:
    """SIGINT or SIGTERM while the loop runs: finish the step in hand (and a validation due),
    write a checkpoint, then stop with KeyboardInterrupt (SIGINT) or
    :class:`~bitnav.errors.Terminated` (SIGTERM). A second signal stops at once. Under torchrun
    the ranks agree on the step they stop after. Only in the main thread (signal handlers live
    there); elsewhere the signals keep their usual effect."""

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(sig) is signal.SIG_IGN:  # a background job's SIGINT stays ignored
                    continue
                self._old[sig] = signal.getsignal(sig)
                signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
        self.signum = signum
        log.warning("%s: stopping after this step, with a checkpoint (signal again to stop at once)",
                    signal.Signals(signum).name)

    def __exit__(self, *exc) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)

    def agreed(self) -> bool:
        """Whether any rank was asked to stop (one all-reduce under torchrun)."""
        return sum_scalar(float(self.signum is not None)) > 0

    def stop(self) -> None:
        raise Terminated() if self.signum == signal.SIGTERM else KeyboardInterrupt()


def run_loop(run_dir: Path, main_proc: bool, module: torch.nn.Module, optimizer: torch.optim.Optimizer,
             settings: LoopSettings, config: dict, hooks: LoopHooks, resume: bool = False,
             interrupt_after: int | None = None) -> dict:
    """Run optimiser steps ``global_step .. settings.total_steps`` and return the trainer state:
    ``global_step``, ``best``, ``best_step``, ``train_seconds``, ``interrupted``, ``stopped_early``
    (with ``settings.patience``: the best had stood for that many validations).

    ``module`` is what the checkpoints hold (the trained module: encoder, projector), ``config``
    the driver's config dict stored in every checkpoint. ``interrupt_after``: stop after that
    many steps as if killed right after a checkpoint (tests).
    """
    state = {"global_step": 0, "best": None, "best_step": None, "train_seconds": 0.0}
    if resume:
        ck = latest_checkpoint(run_dir)
        if ck is None:
            raise InputError(f"{run_dir}: nothing to resume (no checkpoints/latest.json)")
        state.update(load_checkpoint(ck, module, optimizer)["trainer"])
        log.info("resumed from %s (step %d)", ck, state["global_step"])
        if main_proc:  # rows logged after that checkpoint, before the run stopped, are logged again
            drop_rows_after(run_dir / "metrics.jsonl", state["global_step"])
    state["interrupted"] = False
    state.setdefault("stopped_early", False)
    total = settings.total_steps

    def checkpoint():
        if main_proc:
            save_checkpoint(run_dir, module, optimizer, state, config, settings.keep_checkpoints)
        barrier()

    with RunLogger(run_dir, main_proc) as logger, StopRequest() as stop:
        bar = tqdm(total=total, initial=state["global_step"], desc=settings.desc, unit="step",
                   disable=not (settings.progress and main_proc), dynamic_ncols=True)
        running = None
        while state["global_step"] < total and not state["stopped_early"]:  # a run that stopped early is done
            loss, running = _one_step(run_dir, module, optimizer, hooks, state, logger, settings, running, bar)
            done = state["global_step"]
            last = done == total
            if hooks.validate is not None and (hooks.validate_at(done) or last):
                _validation(module, hooks, state, logger, settings.select_metric, main_proc)
                if settings.patience and state.get("since_best", 0) >= settings.patience and not last:
                    log.info("step %d: %s has not beaten step %d's for %d validations; stopping", done,
                             settings.select_metric, state["best_step"], settings.patience)
                    state["stopped_early"] = True
                    checkpoint()
                    break
            stopping = stop.agreed()
            if done % settings.checkpoint_every == 0 or hooks.checkpoint_at(done) or last or stopping:
                checkpoint()
            if stopping and not last:
                bar.close()
                stop.stop()
            if interrupt_after is not None and done >= interrupt_after and not last:
                checkpoint()
                state["interrupted"] = True
                break
        bar.close()
        if hooks.validate is None and not state["interrupted"] and main_proc:
            hooks.save_best({}, state["global_step"])
    barrier()
    return state


def drop_rows_after(metrics: Path, step: int) -> int:
    """Rewrite ``metrics`` (atomically) without the rows of steps after ``step``; returns how
    many were dropped. A line that is not a JSON row (a write cut by a kill) goes too."""
    if not metrics.exists():
        return 0
    kept, dropped = [], 0
    for line in metrics.read_text().splitlines():
        try:
            row = json.loads(line)
            ok = isinstance(row, dict) and int(row.get("step", 0)) <= step
        except (ValueError, TypeError):
            ok = False
        if ok:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        write_text(metrics, "".join(f"{line}\n" for line in kept))
    return dropped


def _one_step(run_dir, module, optimizer, hooks: LoopHooks, state: dict, logger, settings: LoopSettings,
              running, bar) -> tuple[float, float]:
    """Optimiser step ``state['global_step']``: its learning rate, the step, a finite-loss check,
    the state, the bar and the logged row. Returns the loss and its running mean."""
    s = state["global_step"]
    t0 = time.perf_counter()
    rate = hooks.lr(s)
    for g in optimizer.param_groups:
        g["lr"] = rate
    module.train()
    out = hooks.step(s)
    loss = float(out["loss"])
    if not math.isfinite(loss):
        bar.close()
        kept = f"best/ keeps step {state['best_step']}" if state["best_step"] is not None else "no best/ was saved"
        raise TrainingDiverged(f"{run_dir}: the loss became {loss} at step {s + 1}; stopped ({kept}). "
                               "Lower the learning rate or raise the temperature.")
    state["global_step"] = done = s + 1
    state["train_seconds"] += time.perf_counter() - t0
    state["timesteps"] = state.get("timesteps", 0) + int(out.get("timesteps", 0))  # trajectory steps trained on
    running = loss if running is None else 0.95 * running + 0.05 * loss
    bar.set_postfix(loss=f"{running:.4f}", lr=f"{rate:.2e}")
    bar.update(1)
    if done % settings.log_every == 0:
        logger.write({"split": "train", "step": done, **hooks.row_extra(done), "loss_ema": running, "lr": rate,
                      **{k: float(v) for k, v in out.items()}, "step_seconds": time.perf_counter() - t0})
    return loss, running


def _validation(module, hooks: LoopHooks, state: dict, logger, key: str, main_proc: bool) -> None:
    """Validate, log the figures, and keep best/ when ``figures[key]`` beats the best so far."""
    t0 = time.perf_counter()
    figures = hooks.validate()
    module.train()
    done = state["global_step"]
    logger.write({"split": "val", "step": done, **hooks.row_extra(done),
                  **{k: v for k, v in figures.items() if isinstance(v, (int, float))},
                  "val_seconds": time.perf_counter() - t0})
    log.info("val step %d: %s", done, ", ".join(f"{k} {v:.4f}" for k, v in figures.items() if isinstance(v, float)))
    state["since_best"] = state.get("since_best", 0) + 1
    if state["best"] is None or figures[key] > state["best"][key]:
        state["best"] = {k: v for k, v in figures.items() if isinstance(v, (int, float))}
        state["best_step"] = done
        state["since_best"] = 0
        if main_proc:
            hooks.save_best(figures, done)


def write_config(run_dir: Path, main_proc: bool, payload: dict) -> None:
    if main_proc:
        write_json(run_dir / "config.json", payload)
