"""Encoder training (Sec. III-B/D): group batches, multi-positive InfoNCE, resumable checkpoints."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import torch

from ..configs import field_defaults
from ..data.feature_table import FeatureTable
from ..data.sampler import GroupBatchSampler
from ..errors import InputError
from ..evaluation.cross_source import rank_metrics, real_executions
from ..evaluation.encoder_eval import evaluate_encoder
from ..features.motion import FEATURE_SETS, end_pose
from ..features.route import dtw_matrix, routes_from_positions
from ..io import write_json
from ..losses.distill import route_distillation, similarity_distillation
from ..losses.infonce import multi_positive_infonce
from ..losses.summary import SlotScores, readout_width, summary_readout_loss
from ..models.autotune import IMPL_CHOICES, TUNE_BATCHES, choose_impl
from ..models.backbones import IMPLS
from ..models.device import rank_device, resolve_device
from ..models.encoder import TrajectoryEncoder, count_parameters
from .config import TrainConfig
from .distributed import average_gradients, barrier, mean_scalar, sum_scalar
from .runner import LoopHooks, LoopSettings, lr_at, run_folder, run_loop, write_config

log = logging.getLogger(__name__)
# options a resumed run may change
RESUMABLE = {"epochs", "max_steps", "patience", "threads", "progress", "device"}  # a run may move to another machine


def build_optimizer(cfg: TrainConfig, params) -> torch.optim.Optimizer:
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)


def init_weights(model: TrajectoryEncoder, start: TrajectoryEncoder, name: str, backward_init: float = 0.0) -> None:
    """Fine-tuning's start: ``start``'s weights into ``model``. The configs must be equal,
    except that the run may add a heading slot the start lacks, or give the start's slot another
    ``slot_input`` (either way its W_3, W_4 keep their random init), and may widen a ``mean`` pooling to ``mean_last`` or ``mean_ends``: the columns of W_1
    (and W_3) that read the new part of h-bar start at zero, so the run starts from exactly
    the start's z. A ``7d_cmd`` run may start from a ``7d`` encoder: the input weights of the
    commands' columns start at zero (z as the start's on the measured motion). A Bi-GRU run
    may also start from a causal GRU (``_init_bigru_from_gru``)."""
    cfg, src = model.config, start.config
    if src.arch == "gru" and cfg.arch == "bigru":
        return _init_bigru_from_gru(model, start, name, backward_init)
    if backward_init:
        raise InputError(f"training option backward_init is for a Bi-GRU run that starts from a causal GRU; "
                         f"{name} is a {src.arch} and the run a {cfg.arch}")
    bare, adds_slot = cfg, bool(cfg.heading_dims and not src.heading_dims)
    new_slot = bool(cfg.heading_dims and src.heading_dims and cfg.slot_input != src.slot_input)
    if adds_slot:
        bare = dataclasses.replace(bare, heading_dims=0, heading_hidden=src.heading_hidden,
                                   heading_scale=src.heading_scale, slot_input=src.slot_input)
    if new_slot:
        bare = dataclasses.replace(bare, slot_input=src.slot_input)
    widen = src.pooling == "mean" and cfg.pooling != "mean"
    if widen:
        bare = dataclasses.replace(bare, pooling="mean")
    more_input = (src.feature_set, cfg.feature_set) == ("7d", "7d_cmd")  # the commands' columns come after the 7-D ones
    if more_input:
        bare = dataclasses.replace(bare, feature_set="7d")
    if src != bare:
        raise InputError(f"{name}: encoder config {src.to_dict()} differs from the run's {cfg.to_dict()}")
    state = start.state_dict()
    if more_input:
        shapes = {k: v.shape for k, v in model.state_dict().items()}
        for key, w in state.items():
            if w.ndim == 2 and shapes[key][1] != w.shape[1]:  # the first layer's input weights
                state[key] = torch.cat([w, w.new_zeros(w.shape[0], shapes[key][1] - w.shape[1])], dim=1)
        log.info("%s reads 7d features: the input weights of the commands' columns start at zero", name)
    if widen:
        for key in ("head.fc1.weight", "head.fc3.weight"):
            if key in state:
                w = state[key]
                state[key] = torch.cat([w, w.new_zeros(w.shape[0], cfg.pooled_dim - w.shape[1])], dim=1)
        log.info("%s pools by mean: W_1's columns for the rest of the run's %s h-bar start at zero", name, cfg.pooling)
    if not (adds_slot or new_slot):
        model.load_state_dict(state)
        return
    state = {k: v for k, v in state.items() if not k.startswith(("head.fc3.", "head.fc4."))}
    missing, unexpected = model.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith(("head.fc3.", "head.fc4.")) for k in missing), (missing, unexpected)
    log.info("%s has %s: the slot's %d weights start at random", name,
             "no heading slot" if adds_slot else f"a slot that reads {src.slot_input}",
             sum(model.state_dict()[k].numel() for k in missing))


def _init_bigru_from_gru(model: TrajectoryEncoder, start: TrajectoryEncoder, name: str, backward_init: float) -> None:
    """A Bi-GRU with ``mean_ends`` pooling that starts at a causal ``mean_last`` GRU's z.

    Each direction gets the GRU's weights (the backward one runs them from the path's end).
    A second layer reads both directions of the first, so the columns of its input weights
    that read the other direction start at zero, and each direction stays a copy of the GRU
    on its own chain. The GRU's h-bar is [mean; last]; the Bi-GRU's is [mean forward; mean
    backward; forward's last; backward's first]: W_1 and W_3 keep the GRU's columns for the
    forward parts and start at zero on the backward ones, so z is the GRU's at the start and
    the backward direction enters as those columns grow. ``backward_init`` > 0 starts those
    columns (and the second layer's cross-direction ones) at that times the model's own fresh
    init instead: z then starts near the GRU's, and the backward direction is read from the
    first step (zero columns grow slowly, so the direction may end up carrying little)."""
    cfg, src = model.config, start.config
    if (src.pooling, cfg.pooling) != ("mean_last", "mean_ends") or dataclasses.replace(
            src, arch="bigru", pooling="mean_ends") != cfg:
        raise InputError(f"{name}: a Bi-GRU starts from a causal GRU only with the GRU's mean_last pooling widened to "
                         f"mean_ends and every other option equal; the GRU has {src.to_dict()}, the run {cfg.to_dict()}")
    H, ref, state = cfg.hidden_size, start.state_dict(), model.state_dict()
    for layer in range(cfg.num_layers):
        for side, d in (("fwd", 0), ("bwd", 1)):
            for w in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                v = ref[f"backbone.rnn.{w}_l{layer}"]
                if w == "weight_ih" and layer > 0:  # [forward | backward] of the layer below
                    key = f"backbone.layers.{layer}.{side}.{w}_l0"
                    cross = backward_init * state[key][:, H:] if d == 0 else backward_init * state[key][:, :H]
                    v = torch.cat([v, cross] if d == 0 else [cross, v], dim=1)
                state[f"backbone.layers.{layer}.{side}.{w}_l0"] = v.clone()
    for key in ("head.fc1.weight", "head.fc3.weight"):
        if key in ref:
            mean, last, fresh = ref[key][:, :H], ref[key][:, H:], backward_init * state[key]
            state[key] = torch.cat([mean, fresh[:, H:2 * H], last, fresh[:, 3 * H:]], dim=1)
    for key, v in ref.items():
        if not key.startswith("backbone.") and key not in ("head.fc1.weight", "head.fc3.weight"):
            state[key] = v.clone()
    model.load_state_dict(state)
    log.info("%s is a causal GRU: both directions start from its weights, the backward ones read by columns of "
             "W_1 at %g times their fresh init%s", name, backward_init, "" if backward_init else ", so the run starts at its z")


def freeze(model: TrajectoryEncoder, prefixes: list[str]) -> None:
    """Keep the parameters whose names start with one of ``prefixes`` fixed (``freeze`` in
    the training config); a prefix that names no parameter, or one that leaves nothing to
    train, is refused."""
    names = [n for n, _ in model.named_parameters()]
    for prefix in prefixes:
        if not any(n.startswith(prefix) for n in names):
            raise InputError(f"training option freeze: {prefix!r} names no parameter of the encoder "
                             f"(its parameters start with {', '.join(sorted({n.split('.')[0] for n in names}))})")
    for n, p in model.named_parameters():
        if n.startswith(tuple(prefixes)):
            p.requires_grad_(False)
    if prefixes and not any(p.requires_grad for p in model.parameters()):
        raise InputError(f"training option freeze: {prefixes} keeps every parameter fixed; nothing would train")


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def train(cfg: TrainConfig, resume: bool = False, force: bool = False, interrupt_after: int | None = None) -> dict:
    """Train an encoder; return the final summary (also written to ``out/results.json``).

    With ``resume=True`` the run continues from ``out/checkpoints/latest.json`` and, since
    batches are drawn from (seed, epoch) and the model has no other randomness, reaches
    the same weights as an uninterrupted run. A fresh run refuses a folder that holds
    another run unless ``force``. ``interrupt_after`` stops the loop after that many
    optimiser steps as if the process had been killed right after a checkpoint (for tests
    of resumption; the schedule does not change).
    """
    if resume and cfg.impl == "auto":  # a resumed run goes on with the implementation it measured
        cfg = dataclasses.replace(cfg, impl=_stored_impl(cfg.out))
    with run_folder(cfg.out, resume, force, cfg.threads, "train", cfg.to_dict(), RESUMABLE,
                    field_defaults(TrainConfig)) as (rank, world, run_dir):
        return _train(cfg, resume, interrupt_after, rank, world, run_dir)


def _stored_impl(out) -> str:
    """The implementation a run folder's config.json records ("auto" where it records none)."""
    try:
        impl = json.loads((Path(out) / "config.json").read_text())["train"].get("impl", "auto")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return "auto"  # the run folder's own checks say what is wrong with it
    return impl if impl in IMPL_CHOICES else "auto"


def _build_model(cfg: TrainConfig, resume: bool):
    """The encoder (seeded, initialised from ``init_from`` on a fresh run, frozen where asked),
    the summary read-out when ``summary_weight`` is set, and the module the checkpoints hold.
    The read-out trains with the encoder and is checkpointed with it, never shipped; a heading
    slot is its own read-out (its unit vector holds the class scores)."""
    _seed_everything(cfg.seed)
    model = TrajectoryEncoder(cfg.encoder)
    if cfg.init_from and not resume:
        init_weights(model, TrajectoryEncoder.from_pretrained(cfg.init_from), cfg.init_from, cfg.backward_init)
    freeze(model, cfg.freeze)
    model.head.slot_grad = cfg.heading_grad
    readout = None
    if cfg.summary_weight:
        readout = (SlotScores() if cfg.encoder.heading_dims else
                   torch.nn.Linear(cfg.encoder.z_dim, readout_width(cfg.summary_targets)))
    trained = model if readout is None else torch.nn.ModuleDict({"encoder": model, "readout": readout})
    return model, readout, trained


def _train(cfg: TrainConfig, resume: bool, interrupt_after, rank: int, world: int, run_dir) -> dict:
    main_proc = rank == 0
    device = rank_device(resolve_device(cfg.device))
    model, readout, trained = _build_model(cfg, resume)
    trained.to(device)
    teacher = load_teacher(cfg).to(device) if cfg.distill_weight else None
    opt = build_optimizer(cfg, [p for p in trained.parameters() if p.requires_grad])
    kin = model.kinematics
    train_ft = FeatureTable.from_file(cfg.data, cfg.encoder.feature_set, kin)
    val_table = (FeatureTable.from_file(cfg.val, cfg.encoder.feature_set, kin, cfg.val_max_groups).table
                 if cfg.val else None)
    sampler = GroupBatchSampler(train_ft.group_id, cfg.groups_per_batch, seed=cfg.seed, rank=rank,
                                world_size=world, lengths=train_ft.lengths, length_buckets=cfg.length_buckets,
                                end_poses=end_pose(train_ft.table.actions, kin) if cfg.hard_negative_ratio else None,
                                hard_negative_ratio=cfg.hard_negative_ratio)
    spe = len(sampler) // cfg.accum_steps  # optimiser steps per epoch
    if spe == 0:
        raise InputError(f"{cfg.data}: too few groups for one optimiser step "
                         f"({len(sampler.members)} groups, {cfg.groups_per_batch * world * cfg.accum_steps} needed)")
    total = spe * cfg.epochs if cfg.max_steps is None else min(spe * cfg.epochs, cfg.max_steps)

    epoch_batches: dict[int, list] = {}

    def batches_of(epoch: int) -> list:
        if epoch not in epoch_batches:  # an epoch's batches depend on (seed, epoch) only
            epoch_batches.clear()
            sampler.set_epoch(epoch)
            epoch_batches[epoch] = list(sampler.batches())
        return epoch_batches[epoch]

    noise = cfg.noise()
    cols = FEATURE_SETS[cfg.encoder.feature_set]
    route_columns = slice(cols.index("cmd:c_x"), cols.index("cmd:c_x") + 2) if "cmd:c_x" in cols else slice(0, 2)

    def batch(members, key=None) -> tuple:  # key: (step, micro-batch), the seed of its noisy executions
        noisy = dict(noise=noise, share=cfg.motion_noise_share, add=cfg.motion_noise_add,
                     seed=(cfg.seed, rank, *key)) if noise is not None and key is not None else {}
        return tuple(t.to(device) for t in train_ft.batch(members, **noisy))

    # the recurrence that is fastest here, measured on the first batches (or the one asked for);
    # the run's config records it, so a resumed run keeps it
    first = [batch(m)[:2] for m in batches_of(0)[:TUNE_BATCHES]]
    choice = choose_impl(model, first, cfg.bf16, cfg.impl)
    if choice["impl"] and world > 1:  # every rank runs rank 0's choice
        choice["impl"] = model.backbone.impl = IMPLS[int(sum_scalar(IMPLS.index(choice["impl"]) if main_proc else 0))]
    if choice["impl"]:
        cfg = dataclasses.replace(cfg, impl=choice["impl"])
    write_config(run_dir, main_proc, {"train": cfg.to_dict(), "world_size": world,
                                      "parameters": count_parameters(model), "device": str(device),
                                      "impl_choice": {k: v for k, v in choice.items() if k != "impl"}})
    log.info("training %s/%s: %d trajectories, %d groups, %d steps/epoch, %d parameters, world %d",
             cfg.encoder.arch, cfg.encoder.feature_set, len(train_ft), len(sampler.members), spe,
             count_parameters(model), world)

    def step(global_step: int) -> dict:
        epoch, s = divmod(global_step, spe)
        micro = batches_of(epoch)[s * cfg.accum_steps:(s + 1) * cfg.accum_steps]
        return train_step(model, opt, [batch(m, (global_step, i)) for i, m in enumerate(micro)], cfg.tau,
                          cfg.grad_clip, cfg.bf16,
                          readout, cfg.summary_weight, cfg.summary_targets, teacher, cfg.distill_weight,
                          cfg.route_weight, cfg.route_sigma, route_columns)

    real = (real_executions(cfg.vlnce, "val_unseen", cfg.val_cross_source, progress=cfg.progress and main_proc)
            if cfg.val_cross_source else None)

    def validate() -> dict:
        m = evaluate_encoder(model, val_table, cfg.tau, cfg.groups_per_batch)
        out = {k: v for k, v in m.items() if isinstance(v, (int, float))}
        if real is not None:  # cross-source top-1 of every follower setting, and the lowest
            model.eval()
            gallery = model.embed_actions(real["gt"])
            target = np.arange(len(gallery))
            for p, q in real["queries"].items():
                out[f"cross_source/{p}"] = float(rank_metrics(model.embed_actions(q), gallery, target)["top1"])
            out["cross_source/min"] = min(out[f"cross_source/{p}"] for p in real["queries"])
        return out

    def save_best(figures: dict, done: int) -> None:
        model.save_pretrained(run_dir / "best", extra={"train": cfg.to_dict(), "step": done,
                                                       **({"val": figures} if figures else {})})

    settings = LoopSettings(total, cfg.log_every, cfg.checkpoint_every, cfg.keep_checkpoints, cfg.select_metric,
                            cfg.progress, f"train {cfg.encoder.arch}", cfg.patience)
    epoch_end = lambda done: done % spe == 0  # noqa: E731
    hooks = LoopHooks(step, lambda s: lr_at(s, total, cfg.lr, cfg.warmup_steps, cfg.schedule, cfg.min_lr_ratio),
                      save_best, validate if val_table is not None else None,
                      validate_at=lambda done: epoch_end(done) and (done // spe) % cfg.val_every == 0,
                      checkpoint_at=epoch_end, row_extra=lambda done: {"epoch": done / spe})
    state = run_loop(run_dir, main_proc, trained, opt, settings, cfg.to_dict(), hooks, resume,
                     interrupt_after=interrupt_after)
    if state["interrupted"]:
        return {"run": str(run_dir), "global_step": state["global_step"], "interrupted": True}
    summary = {"run": str(run_dir), "global_step": state["global_step"], "epochs_done": state["global_step"] // spe,
               "best": state["best"], "best_step": state["best_step"],
               "best_epoch": None if state["best_step"] is None else state["best_step"] / spe,
               "stopped_early": state["stopped_early"],
               "train_seconds": round(state["train_seconds"], 1), "timesteps": state.get("timesteps"),
               "timesteps_per_second": (state["timesteps"] / state["train_seconds"]
                                        if state.get("timesteps") and state["train_seconds"] > 0 else None),
               "config": cfg.to_dict()}
    if main_proc:
        write_json(run_dir / "results.json", summary)
    barrier()
    return summary


def load_teacher(cfg: TrainConfig) -> TrajectoryEncoder:
    """The frozen teacher of ``distill_from``: it must read the student's features."""
    teacher = TrajectoryEncoder.from_pretrained(cfg.distill_from).eval().requires_grad_(False)
    t, s = teacher.config, cfg.encoder
    if (t.feature_set, t.step_length, t.turn_angle_deg) != (s.feature_set, s.step_length, s.turn_angle_deg):
        raise InputError(f"distill_from {cfg.distill_from}: the teacher reads {t.feature_set} features at "
                         f"{t.step_length} m / {t.turn_angle_deg} deg, the student {s.feature_set} at "
                         f"{s.step_length} m / {s.turn_angle_deg} deg")
    return teacher


def train_step(model: TrajectoryEncoder, opt: torch.optim.Optimizer, micro_batches, tau: float,
               grad_clip: float = 1.0, bf16: bool = False, readout: torch.nn.Module | None = None,
               summary_weight: float = 0.0, summary_targets: str = "all",
               teacher: TrajectoryEncoder | None = None, distill_weight: float = 0.0,
               route_weight: float = 0.0, route_sigma: float = 0.1, route_columns: slice = slice(0, 2)) -> dict:
    """One optimiser step over one or more micro-batches ``(x, lengths, group_id)``.

    The loss is Eq. (15), plus ``summary_weight`` times the summary read-out's error when a
    ``readout`` is given (losses/summary.py; ``summary_targets`` names its target set), plus
    ``distill_weight`` times the KL to a frozen ``teacher``'s batch neighbourhoods
    (losses/distill.py, at the same tau), plus ``route_weight`` times the KL to the batch's
    route neighbourhoods (logits -DTW / ``route_sigma`` of the routes in the features'
    ``route_columns``: the 7-D features' positions, or ``7d_cmd``'s commanded ones, so that
    the route of a noisy execution is the route it was sent along; features/route.py).
    Gradients are averaged over the micro-batches and, under torchrun, over ranks before
    clipping. Returns the loss (averaged over ranks),
    its summary part and the gradient norm.
    """
    params = [p for p in list(model.parameters()) + (list(readout.parameters()) if readout is not None else [])
              if p.requires_grad]
    opt.zero_grad(set_to_none=True)
    loss_sum, summary_sum, distill_sum, route_sum = 0.0, 0.0, 0.0, 0.0
    for x, lengths, y in micro_batches:
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=bf16):
            z = model(x, lengths).z
        loss = multi_positive_infonce(z.float(), y, tau)["loss"]
        if readout is not None:
            summary = summary_readout_loss(summary_targets, readout, model.heading_slot(z.float()), x, lengths)
            loss = loss + summary_weight * summary
            summary_sum += float(summary.detach()) / len(micro_batches)
        if teacher is not None:
            with torch.no_grad():
                z_teacher = teacher(x, lengths).z.float()
            distill = similarity_distillation(z.float(), z_teacher, tau)
            loss = loss + distill_weight * distill
            distill_sum += float(distill.detach()) / len(micro_batches)
        if route_weight:
            positions = x[..., route_columns].detach().cpu().numpy()
            dtw = torch.from_numpy(dtw_matrix(routes_from_positions(positions, lengths.tolist())))
            route = route_distillation(z.float(), dtw.to(z.device), tau, route_sigma)
            loss = loss + route_weight * route
            route_sum += float(route.detach()) / len(micro_batches)
        loss = loss / len(micro_batches)
        loss.backward()
        loss_sum += float(loss.detach())
    average_gradients(params)
    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, grad_clip)) if grad_clip > 0 else float("nan")
    if np.isfinite(loss_sum):
        opt.step()  # a non-finite loss stops the run before these weights are kept
    out = {"loss": mean_scalar(loss_sum), "grad_norm": grad_norm,
           "timesteps": sum(int(lengths.sum()) for _, lengths, _ in micro_batches)}
    if readout is not None:
        out["summary_ce" if summary_targets == "heading_class" else "summary_mse"] = mean_scalar(summary_sum)
    if teacher is not None:
        out["distill_kl"] = mean_scalar(distill_sum)
    if route_weight:
        out["route_kl"] = mean_scalar(route_sum)
    return out
