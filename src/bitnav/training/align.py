"""Alignment training (Sec. III-E / IV-C): only the projector learns.

Training examples pair a trajectory with a query and its exact answer. Trajectories come
from two pools: R2R groups (optionally cut to a random prefix, since the memory is read
mid-episode) and random trajectories drawn like the evaluation protocol (lengths 20-124,
uniform actions) with another seed. The frozen encoder embeds every pool trajectory once,
up front; each step then runs projector -> language model -> loss on the answer tokens.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..bridge.alignment import TrajectoryLM
from ..bridge.backends import warn_if_bf16_is_emulated
from ..bridge.pairing import encoder_config_sha, encoder_sha, load_trajectory_lm
from ..bridge.projector import TrajectoryProjector
from ..bridge.prompts import user_text
from ..configs import field_defaults, from_known_keys
from ..data.groups import read_groups
from ..data.procedural import random_trajectories
from ..data.robot import Execution, NoisyExecutions
from ..errors import InputError
from ..evaluation.qa import evaluate_qa
from ..evaluation.robustness import encoder_output
from ..features.motion import motion_features_from_poses
from ..io import write_json
from ..models.device import rank_device, resolve_device
from ..models.encoder import TrajectoryEncoder
from ..queries import (
    HEADING_EDGE_QUERIES,
    QUERIES,
    answer_from_poses,
    answers,
    heading_class,
    lattice_headings,
    near_heading_edge,
    on_boundary,
    turned_degrees,
)
from .distributed import average_gradients, barrier, mean_scalar, sum_scalar
from .runner import LoopHooks, LoopSettings, lr_at, run_folder, run_loop, write_config

log = logging.getLogger(__name__)


@dataclass
class AlignConfig:
    checkpoint: str = ""  # the frozen encoder (run folder or saved encoder)
    lm: str = "smollm2"  # --lm spec (see bitnav.bridge.backends)
    out: str = "runs/align"
    projector_input: str = "pooled"  # z | hidden | pooled | summary (the fixed-summary baseline)
    projector_hidden: int = 1024
    queries: tuple[str, ...] = tuple(QUERIES)
    query_weights: dict[str, float] | None = None  # query -> relative chance of being asked (default: equal)
    init_from: str | None = None  # a projector folder whose weights start the run (same shape; see initial_projector)
    train_groups: str | None = None  # R2R group file for the trajectory pool
    group_prefix_prob: float = 0.5  # chance that a group trajectory is cut to a random prefix
    class_balance: float = 0.5  # answer classes drawn with p ~ frequency**class_balance (1: as they come, 0: uniform)
    boundary_weights: dict[str, float] | None = None  # query -> weight, within its class, of items one action from another answer
    # queries whose answer classes are drawn within each source of the pool (random trajectories,
    # R2R groups): each (source, answer) pair is a class of the draw, so an answer common in one
    # source (Q2 `forward` on R2R) does not stand in for the same answer from the other
    source_classes: tuple[str, ...] = ()
    # > 0: an auxiliary loss of this weight: linear heads read every query's answer from the memory
    # token, on aux_batch pool trajectories a step, through the projector alone (the heads are
    # dropped when the projector is saved)
    aux_weight: float = 0.0
    aux_batch: int = 256
    # with aux_weight: one more head reads the net heading on the turn lattice (24 classes at 15
    # degrees; Q1 lumps 11 of them into `left`), its cross-entropy added to the queries' mean
    aux_heading: bool = False
    # noisy executions in the pool (a robot's memory reads measured poses): this share of the
    # pool's R2R trajectories joins it once more, executed by one of the motion_noise presets
    # (bitnav.data.robot, noise scaled by U(motion_noise_levels)); the encoder reads the measured
    # poses, the answers come from the true poses (bitnav.queries.answer_from_poses)
    motion_noise: tuple[str, ...] = ()
    motion_noise_levels: tuple[float, float] = (1.0, 1.0)
    motion_noise_share: float = 0.5
    # with boundary_weights: a noisy execution counts as a boundary item of q1 / net_turn when its
    # true heading lies within half a lattice turn of an answer edge (queries.near_heading_edge),
    # not when its commands do
    boundary_from_poses: bool = False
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
    prefix_cache: bool = True  # reuse the keys/values of the chat header before <traj> (same loss, fewer FLOPs)
    seed: int = 0
    val_trajectories: int = 120
    select_metric: str = "mean"  # best/ by this validation figure: mean accuracy or balanced_mean
    val_every: int = 250
    checkpoint_every: int = 50
    keep_checkpoints: int = 2
    log_every: int = 10
    threads: int | None = None
    device: str = "auto"  # the language model's and the projector's: cpu, cuda, cuda:N, auto
    progress: bool = True

    def __post_init__(self):
        self.queries = tuple(self.queries)
        self.source_classes = tuple(self.source_classes)
        self.motion_noise = tuple(self.motion_noise)
        self.motion_noise_levels = tuple(float(v) for v in self.motion_noise_levels)
        if not 0.0 <= self.motion_noise_share <= 1.0:
            raise InputError(f"motion_noise_share must lie in [0, 1], got {self.motion_noise_share}")
        if self.motion_noise:
            if len(self.motion_noise_levels) != 2:
                raise InputError(f"motion_noise_levels: expected [lo, hi], got {list(self.motion_noise_levels)}")
            if self.projector_input == "summary":
                raise InputError("motion_noise needs an encoder input: the summary baseline reads the commands only")
            self.noisy_executions()  # unknown presets and bad levels fail here, before any work
        unknown = [q for q in self.queries if q not in QUERIES]
        if unknown:
            raise InputError(f"unknown query {unknown[0]!r} (choose from {', '.join(QUERIES)})")
        untrained = [q for q in self.source_classes if q not in self.queries]
        if untrained:
            raise InputError(f"source_classes names {untrained[0]!r}, which is not among the queries trained on")
        self.query_weights = self._per_query("query_weights", self.query_weights, zero_ok=True)
        if self.query_weights and not any(self.query_weights.get(q, 1.0) > 0 for q in self.queries):
            raise InputError("query weights must not all be 0")
        self.boundary_weights = self._per_query("boundary_weights", self.boundary_weights, zero_ok=False)
        if not (np.isfinite(self.aux_weight) and self.aux_weight >= 0) or self.aux_batch < 1:
            raise InputError(f"aux_weight must be finite and >= 0 and aux_batch >= 1, got {self.aux_weight} "
                             f"and {self.aux_batch}")
        if self.boundary_from_poses and not (self.motion_noise and self.boundary_weights):
            raise InputError("boundary_from_poses needs motion_noise and boundary_weights (it flags noisy executions)")
        if self.aux_heading and self.aux_weight == 0:
            raise InputError("aux_heading needs aux_weight > 0 (the heading head is part of the auxiliary loss)")
        if not 0.0 <= self.class_balance <= 1.0:
            raise InputError(f"class_balance must lie in [0, 1], got {self.class_balance}")
        if self.select_metric not in ("mean", "balanced_mean"):
            raise InputError(f"select_metric must be mean or balanced_mean, got {self.select_metric!r}")

    def _per_query(self, field: str, weights, zero_ok: bool) -> dict[str, float] | None:
        if weights is None:
            return None
        weights = {str(q): float(w) for q, w in dict(weights).items()}
        bad = [q for q in weights if q not in self.queries]
        if bad:
            raise InputError(f"{field} names {bad[0]!r}, which is not among the queries trained on")
        if any(not np.isfinite(w) or w < 0 or (w == 0 and not zero_ok) for w in weights.values()):
            raise InputError(f"{field} must be finite and {'>= 0' if zero_ok else '> 0'}")
        return weights

    def noisy_executions(self) -> NoisyExecutions | None:
        return NoisyExecutions(self.motion_noise, self.motion_noise_levels) if self.motion_noise else None

    @property
    def setup(self) -> str:
        """The prompt setup this projector fills: ``summary`` for the baseline, else ``bite``."""
        return "summary" if self.projector_input == "summary" else "bite"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["queries"] = list(self.queries)
        d["motion_noise"], d["motion_noise_levels"] = list(self.motion_noise), list(self.motion_noise_levels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "AlignConfig":
        return from_known_keys(cls, d, "alignment")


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


def noisy_pool(cfg: AlignConfig, pool: Sequence[np.ndarray], kin) -> tuple[list[int], list[Execution]]:
    """The pool's R2R trajectories (after the random ones) that join it once more as noisy
    executions, and those executions; deterministic in ``cfg.seed``."""
    noisy = cfg.noisy_executions()
    r2r = np.arange(min(cfg.random_trajectories, len(pool)), len(pool))
    if noisy is None or not len(r2r):
        return [], []
    rng = np.random.default_rng([cfg.seed, 19])
    chosen = np.sort(rng.choice(r2r, size=int(round(cfg.motion_noise_share * len(r2r))), replace=False))
    return [int(i) for i in chosen], [noisy.execution(pool[i], rng, kin) for i in chosen]


def boundary_flags(cfg: AlignConfig, pool: list, runs: Sequence[Execution], kin) -> dict[str, np.ndarray]:
    """Per query of ``boundary_weights``, which pool items sit next to an answer boundary: by
    their commands (``queries.on_boundary``), or, with ``boundary_from_poses``, the noisy
    executions (the last ``len(runs)`` items) of q1 and net_turn by their true heading."""
    boundary = {q: on_boundary(q, pool, kin) for q in (cfg.boundary_weights or {})}
    if cfg.boundary_from_poses and runs:
        for q in set(boundary) & set(HEADING_EDGE_QUERIES):
            boundary[q][len(pool) - len(runs):] = [near_heading_edge(q, r.true_poses, kin) for r in runs]
    return boundary


def pose_heading_class(poses: np.ndarray, kin) -> int:
    """The net heading of ``poses`` (T+1, 3) rounded to the turn lattice, as :func:`heading_class`."""
    return int(round(turned_degrees(poses) / kin.turn_angle_deg)) % lattice_headings(kin)


def initial_projector(cfg: AlignConfig) -> tuple[TrajectoryProjector | None, bool]:
    """The projector ``cfg.init_from`` names (None without one), and whether its input
    statistics must be recomputed: a projector aligned to another encoder of the same shape
    (a fine-tune of the one it was trained on) may start a realignment to this one, and a
    ``pooled`` projector may start a ``pooled_slot`` run (:func:`_widened_to_slot`)."""
    if not cfg.init_from:
        return None, False
    projector = TrajectoryProjector.from_pretrained(cfg.init_from)
    widen = (projector.config.input, cfg.projector_input) == ("pooled", "pooled_slot")
    if (projector.config.input != cfg.projector_input and not widen) or projector.config.hidden_dim != cfg.projector_hidden:
        raise InputError(f"{cfg.init_from}: a {projector.config.input} projector with {projector.config.hidden_dim} "
                         f"hidden units, not the {cfg.projector_input} / {cfg.projector_hidden} of this run")
    if widen:
        return _widened_to_slot(projector, cfg), True
    sha = encoder_sha(cfg.checkpoint)
    if not projector.config.encoder_sha256 or projector.config.encoder_sha256 == sha:
        projector.config = dataclasses.replace(projector.config, encoder_sha256=sha,
                                               encoder_config_sha256=encoder_config_sha(cfg.checkpoint))
        return projector, False
    log.info("%s was aligned to another encoder: its weights start the run on %s, its input statistics are "
             "recomputed", cfg.init_from, cfg.checkpoint)
    projector.config = dataclasses.replace(projector.config, encoder_sha256=sha,
                                           encoder_config_sha256=encoder_config_sha(cfg.checkpoint))
    return projector, True


def _widened_to_slot(projector: TrajectoryProjector, cfg: AlignConfig) -> TrajectoryProjector:
    """A ``pooled`` projector as a ``pooled_slot`` one: W_1's columns for the heading slot start
    at zero, so the run starts from the given projector's tokens (its input statistics are
    recomputed on this run's pool)."""
    enc = TrajectoryEncoder.from_pretrained(cfg.checkpoint).config
    wide = TrajectoryProjector(dataclasses.replace(projector.config, input="pooled_slot",
                                                   in_dim=enc.output_dim("pooled_slot"),
                                                   encoder_sha256=encoder_sha(cfg.checkpoint),
                                                   encoder_config_sha256=encoder_config_sha(cfg.checkpoint)))
    state = projector.state_dict()
    first = next(k for k, v in state.items() if v.ndim == 2)  # W_1 (the first layer's weight)
    extra = wide.config.in_dim - projector.config.in_dim
    state[first] = torch.cat([state[first], state[first].new_zeros(state[first].shape[0], extra)], dim=1)
    state["input_mean"] = torch.cat([state["input_mean"], state["input_mean"].new_zeros(extra)])
    state["input_std"] = torch.cat([state["input_std"], state["input_std"].new_ones(extra)])
    wide.load_state_dict(state)
    log.info("%s reads pooled: W_1's %d columns for the heading slot start at zero", cfg.init_from, extra)
    return wide


def build_model(cfg: AlignConfig, projector=None) -> TrajectoryLM:
    """The frozen encoder and language model of ``cfg`` with ``projector`` (else the one
    ``cfg.init_from`` names, else a fresh one)."""
    if projector is None:
        projector, _ = initial_projector(cfg)
    return load_trajectory_lm(cfg.checkpoint, cfg.lm, projector, projector_input=cfg.projector_input,
                              projector_hidden=cfg.projector_hidden, seed=cfg.seed,
                              device=str(rank_device(resolve_device(cfg.device))))


RESUMABLE = {"steps", "threads", "progress", "val_every", "device"}


def draw_classes(targets: dict[str, list[str]], source_classes: Sequence[str], n_random: int) -> dict[str, list[str]]:
    """The classes the sampler draws by: each query's answers, split by source (the pool's
    first ``n_random`` trajectories are random, the rest R2R) for the queries in
    ``source_classes``. The answers the model is trained to give are unchanged."""
    return {q: ([f"{'random' if i < n_random else 'r2r'}|{t}" for i, t in enumerate(labels)]
                if q in source_classes else labels) for q, labels in targets.items()}


class BalancedQuerySampler:
    """Draws (query, trajectory) pairs: a query (uniformly, or by ``query_weights``), then one of its answer classes with
    probability proportional to frequency**``balance``, then a trajectory of that class.

    ``balance`` 1 draws trajectories as they come (rare answers stay rare), 0 makes every
    answer class equally likely; in between (0.5: square-root frequencies) rare answers such
    as Q1 ``behind`` are seen often enough to be learnt without trading the common ones away.

    ``boundary`` (query -> bool per trajectory, see ``queries.on_boundary``) with
    ``boundary_weights`` (query -> w) draws a class's boundary members w times as often as
    its others; the class shares stay as they were.
    """

    def __init__(self, targets: dict[str, list[str]], balance: float, query_weights: dict[str, float] | None = None,
                 boundary: dict[str, np.ndarray] | None = None, boundary_weights: dict[str, float] | None = None):
        self.queries = list(targets)
        w = np.array([(query_weights or {}).get(q, 1.0) for q in self.queries], dtype=np.float64)
        self.query_p = w / w.sum()
        self.classes = {}
        self.member_cdf = {}  # (query, class) -> cumulative member weights, where they are not uniform
        for q, labels in targets.items():
            labels = np.asarray(labels)
            names, inverse = np.unique(labels, return_inverse=True)
            members = [np.flatnonzero(inverse == k) for k in range(len(names))]
            p = np.array([len(m) for m in members], dtype=np.float64) ** balance
            self.classes[q] = (members, p / p.sum())
            bw = (boundary_weights or {}).get(q, 1.0)
            if bw != 1.0:
                if boundary is None or q not in boundary:
                    raise ValueError(f"boundary weight for {q} without its boundary flags")
                for k, m in enumerate(members):
                    cdf = np.cumsum(np.where(boundary[q][m], bw, 1.0))
                    self.member_cdf[q, k] = cdf / cdf[-1]

    def draw(self, rng: np.random.Generator, n: int) -> tuple[list[str], np.ndarray]:
        qs = rng.choice(self.queries, size=n, p=self.query_p)
        idx = np.empty(n, dtype=np.int64)
        for j, q in enumerate(qs):
            members, p = self.classes[q]
            k = int(rng.choice(len(members), p=p))
            m, cdf = members[k], self.member_cdf.get((q, k))
            pick = int(rng.integers(len(m))) if cdf is None else min(int(np.searchsorted(cdf, rng.random(), "right")),
                                                                    len(m) - 1)
            idx[j] = m[pick]
        return list(qs), idx


class AnswerHeads(torch.nn.Module):
    """One linear read-out per query, from the memory token to the query's answer classes:
    an auxiliary objective that asks the token to carry each answer in a linearly readable
    form (the language model reads the token through linear maps too). With
    ``heading_classes`` one more head reads the net heading on the turn lattice."""

    def __init__(self, dim: int, queries: Sequence[str], heading_classes: int = 0):
        super().__init__()
        self.heads = torch.nn.ModuleDict({q: torch.nn.Linear(dim, len(QUERIES[q].choices)) for q in queries})
        self.heading = torch.nn.Linear(dim, heading_classes) if heading_classes else None

    def loss(self, tokens: torch.Tensor, labels: dict[str, torch.Tensor]) -> torch.Tensor:
        """Mean over queries of the cross-entropy of each head's answer (class indices), plus
        the heading head's cross-entropy (``labels["heading"]``) where there is one."""
        ce = torch.nn.functional.cross_entropy
        out = torch.stack([ce(head(tokens), labels[q]) for q, head in self.heads.items()]).mean()
        return out if self.heading is None else out + ce(self.heading(tokens), labels["heading"])


def align(cfg: AlignConfig, resume: bool = False, force: bool = False) -> dict:
    """Train the projector; returns the summary written to ``out/results.json``."""
    with run_folder(cfg.out, resume, force, cfg.threads, "align", cfg.to_dict(), RESUMABLE,
                    field_defaults(AlignConfig)) as (rank, world, run_dir):
        return _align(cfg, resume, rank, world, run_dir)


def _alignment_pool(cfg: AlignConfig, tlm: TrajectoryLM, answer_heads: bool, standardise: bool):
    """The training pool, embedded once: its trajectories, their encoder inputs, each query's
    answers, the balanced sampler over them and the answer heads' labels. ``standardise``
    sets the projector's input statistics from the pool (a fresh, not a resumed, projector)."""
    t0 = time.perf_counter()
    kin = tlm.encoder.kinematics
    pool = trajectory_pool(cfg)
    feats = tlm.encoder_inputs_batched(pool)  # (N, in_dim)
    targets = {q: answers(q, pool, kin)[0] for q in cfg.queries}
    heading = [heading_class(a, kin) for a in pool]
    chosen, runs = noisy_pool(cfg, pool, kin)
    if runs:  # the commands join the pool again: their prompts and the answers of what was done are unchanged
        fs = tlm.encoder.config.feature_set
        noisy = [motion_features_from_poses(r.measured_poses, r.commands, fs, kin=kin) for r in runs]
        order = np.argsort([len(f) for f in noisy], kind="stable")
        part = torch.empty((len(noisy), feats.shape[1]), dtype=feats.dtype)
        for s in range(0, len(order), 512):
            idx = order[s:s + 512]
            part[torch.as_tensor(idx)] = encoder_output(tlm.encoder, [noisy[k] for k in idx],
                                                        tlm.projector.config.input).to(feats.dtype).cpu()
        feats = torch.cat([feats, part.to(feats.device)])
        for q in cfg.queries:
            targets[q] = targets[q] + [answer_from_poses(q, r.commands, r.true_poses, kin)[0] for r in runs]
        heading += [pose_heading_class(r.true_poses, kin) for r in runs]
        pool = pool + [pool[i] for i in chosen]
    if standardise:
        tlm.projector.set_input_statistics(feats)  # mu, sigma of the input standardisation
    boundary = boundary_flags(cfg, pool, runs, kin)
    sampler = BalancedQuerySampler(draw_classes(targets, cfg.source_classes, cfg.random_trajectories),
                                   cfg.class_balance, cfg.query_weights, boundary, cfg.boundary_weights)
    labels = ({q: torch.as_tensor([QUERIES[q].choices.index(t) for t in targets[q]]) for q in cfg.queries}
              if answer_heads else {})
    if cfg.aux_heading:
        labels["heading"] = torch.as_tensor(heading)
    log.info("alignment pool: %d trajectories (%d of them noisy executions) embedded in %.0f s; projector %d "
             "parameters (%s input)", len(pool), len(runs), time.perf_counter() - t0,
             tlm.projector.num_parameters(), tlm.projector.config.input)
    return pool, feats, targets, sampler, labels


def _align(cfg: AlignConfig, resume: bool, rank: int, world: int, run_dir: Path) -> dict:
    main_proc = rank == 0
    projector, restandardise = initial_projector(cfg)
    tlm = build_model(cfg, projector)
    warn_if_bf16_is_emulated(cfg.bf16, tlm.device.type)
    proj = tlm.projector
    units = lattice_headings(tlm.encoder.kinematics)
    heads = (AnswerHeads(proj.config.out_dim, cfg.queries, units if cfg.aux_heading else 0).to(tlm.device)
             if cfg.aux_weight > 0 else None)
    extra = list(heads.parameters()) if heads is not None else []
    opt = torch.optim.AdamW(list(proj.parameters()) + extra, lr=cfg.lr, weight_decay=cfg.weight_decay)
    trained = proj if heads is None else torch.nn.ModuleDict({"projector": proj, "answer_heads": heads})
    write_config(run_dir, main_proc, {"align": cfg.to_dict(), "world_size": world,
                                      "projector": proj.config.to_dict(),
                                      "projector_parameters": proj.num_parameters()})
    pool, feats, targets, sampler, labels = _alignment_pool(cfg, tlm, heads is not None,
                                                            not resume and (not cfg.init_from or restandardise))
    val = random_trajectories(cfg.val_trajectories, cfg.random_seed + 1) if cfg.val_trajectories else []

    def step(global_step: int) -> dict:
        rng = np.random.default_rng([cfg.seed, global_step])  # the global batch of this step
        n = cfg.batch_size * world
        mine = slice(rank * cfg.batch_size, (rank + 1) * cfg.batch_size)
        qs, idx = sampler.draw(rng, n)
        qs, idx = qs[mine], idx[mine]
        prompts = [tlm.format_prompt(user_text(cfg.setup, QUERIES[q].question, actions=pool[i]))
                   for q, i in zip(qs, idx)]
        # each rank's mean over its answer tokens, re-weighted so that the averaged gradient is
        # the gradient of the mean over all answer tokens of the global batch (= one process)
        scale = lambda n: n * world / sum_scalar(n)  # noqa: E731
        aux = {}

        def aux_loss() -> torch.Tensor:  # this rank's slice of the step's global draw, as for the prompts
            j = np.random.default_rng([cfg.seed, global_step, 1]).integers(len(pool), size=cfg.aux_batch * world)
            j = torch.as_tensor(j[rank * cfg.aux_batch:(rank + 1) * cfg.aux_batch])
            value = heads.loss(tlm.trajectory_vectors(encoder_inputs=feats[j]).float(),
                               {q: y[j] for q, y in labels.items()})
            aux["aux_loss"] = float(value.detach())
            return cfg.aux_weight * value

        loss = tlm.train_step(opt, prompts, [targets[q][i] for q, i in zip(qs, idx)],
                              encoder_inputs=feats[torch.as_tensor(idx)], autocast_bf16=cfg.bf16,
                              grad_clip=cfg.grad_clip, before_step=average_gradients, loss_scale=scale,
                              prefix_cache=cfg.prefix_cache, extra_loss=aux_loss if heads is not None else None,
                              extra_parameters=extra)
        return {"loss": mean_scalar(loss), **{k: mean_scalar(v) for k, v in aux.items()}}

    def validate() -> dict:
        res = evaluate_qa({cfg.setup: tlm}, val, cfg.queries, setups=(cfg.setup,), progress=False,
                          bf16=cfg.bf16)["accuracy"][cfg.setup]
        acc = {q: r["overall"] for q, r in res.items()}
        acc["mean"] = float(np.mean(list(acc.values())))
        acc.update({f"{q}_balanced": r["balanced"] for q, r in res.items()})
        acc["balanced_mean"] = float(np.mean([r["balanced"] for r in res.values()]))
        return acc

    def save_best(figures: dict, done: int) -> None:
        proj.save_pretrained(run_dir / "best", extra={"align": cfg.to_dict(), "step": done,
                                                      **({"val": figures} if figures else {})})

    settings = LoopSettings(cfg.steps, cfg.log_every, cfg.checkpoint_every, cfg.keep_checkpoints,
                            cfg.select_metric, cfg.progress, f"align {cfg.setup}")
    hooks = LoopHooks(step, lambda s: lr_at(s, cfg.steps, cfg.lr, cfg.warmup_steps, cfg.schedule, cfg.min_lr_ratio),
                      save_best, validate if val else None, validate_at=lambda done: done % cfg.val_every == 0)
    state = run_loop(run_dir, main_proc, trained, opt, settings, cfg.to_dict(), hooks, resume)
    summary = {"run": str(run_dir), "global_step": state["global_step"], "best": state["best"],
               "best_step": state["best_step"], "train_seconds": round(state["train_seconds"], 1),
               "projector_parameters": proj.num_parameters(), "config": cfg.to_dict()}
    if main_proc:
        write_json(run_dir / "results.json", summary)
    barrier()
    return summary
