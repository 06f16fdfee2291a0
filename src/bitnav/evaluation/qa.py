"""Trajectory question answering, Sec. IV-C: four setups side by side.

For every trajectory and query the model answers once, at the end of the trajectory:

- ``bite``: the prompt holds one ``<traj>`` token filled with the projected memory vector;
- ``summary``: the same token filled from the fixed summary vector (the baseline of what
  a learned memory adds; its own projector, aligned with the same recipe);
- ``no_history``: the question alone;
- ``text_history``: every past action spelled out before the question.

Two protocols: ``random`` (the paper's: 10 random trajectories of every length 20-124) and
``r2r`` (prefixes of the official val_unseen action sequences, asked every ``every`` steps
along each path, as a navigator asks its memory mid-path).

Answers are generated greedily and read by :func:`parse_answer`, which takes the choice
that appears first in the reply (``left`` is read as ``turn left`` for q2). Accuracy is
reported overall, per length bin (15-35, 35-55, 55-75, 75-100, 100-125, as Table I), per
answer class with a confusion matrix, and as balanced accuracy (the mean over classes).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..bridge.alignment import TrajectoryLM
from ..bridge.prompts import SETUPS, TOKEN_SETUPS, user_text
from ..data.procedural import random_trajectories
from ..errors import InputError
from ..queries import answers, get_query

log = logging.getLogger(__name__)
BINS = ((15, 35), (35, 55), (55, 75), (75, 100), (100, 125))
# Room for a sentence: the model without memory answers "The robot is facing to the left",
# and a cut after six tokens would score it wrong for its wording, not its answer.
MAX_NEW_TOKENS = 24
_SYNONYMS = {"q2": {"left": "turn left", "right": "turn right", "forwards": "forward"}}


def bin_label(lo: int, hi: int) -> str:
    return f"{lo}-{hi}"


def length_bin(n: int) -> str | None:
    for lo, hi in BINS:
        if lo <= n < hi:
            return bin_label(lo, hi)
    return None


def parse_answer(query: str, reply: str) -> str | None:
    """The choice that a free-text reply names first (None if it names none)."""
    text = reply.lower()
    q = get_query(query)
    cands = {c.lower(): c for c in q.choices}
    for syn, target in _SYNONYMS.get(query, {}).items():
        cands.setdefault(syn, target)
    best, best_pos = None, len(text) + 1
    for key, choice in sorted(cands.items(), key=lambda kv: -len(kv[0])):  # longer names first
        m = re.search(r"(?<![\w<>])" + re.escape(key) + r"(?![\w])", text)
        if m and m.start() < best_pos:
            best, best_pos = choice, m.start()
    return best


def first_per_length(trajectories, n: int) -> list[int]:
    """Indices of the first ``n`` trajectories of every length, in their order."""
    seen: dict[int, int] = {}
    keep = []
    for i, t in enumerate(trajectories):
        seen[len(t)] = seen.get(len(t), 0) + 1
        if seen[len(t)] <= n:
            keep.append(i)
    return keep


def ask(tlm: TrajectoryLM, trajectories: Sequence[np.ndarray], query: str, setup: str,
        batch_size: int = 16, max_new_tokens: int = MAX_NEW_TOKENS, progress: bool = True,
        bf16: bool = False) -> list[str]:
    """Generated replies of one setup to one query, one per trajectory (``tlm``'s projector
    fills the token of the ``bite`` and ``summary`` setups).

    Without a token the prompt depends on the trajectory only through its last action line,
    so many trajectories share one prompt (on the r2r protocol most of them): each distinct
    prompt is decoded once and its reply given to all of them (greedy decoding is a function
    of the prompt).
    """
    q = get_query(query)
    prompts = [tlm.format_prompt(user_text(setup, q.question, actions=t)) for t in trajectories]
    if setup in TOKEN_SETUPS:
        todo = list(range(len(trajectories)))
    else:
        first: dict[str, int] = {}
        todo = [first.setdefault(p, i) for i, p in enumerate(prompts) if p not in first]
    order = sorted(todo, key=lambda i: len(trajectories[i]))  # similar prompt lengths together
    reply: dict[int, str] = {}
    for s in tqdm(range(0, len(order), batch_size), desc=f"{setup}/{query}", unit="batch", disable=not progress):
        idx = order[s:s + batch_size]
        e = tlm.trajectory_vectors([trajectories[i] for i in idx]) if setup in TOKEN_SETUPS else None
        replies = tlm.generate([prompts[i] for i in idx], e, max_new_tokens=max_new_tokens, autocast_bf16=bf16)
        reply.update(zip(idx, replies))
    if setup in TOKEN_SETUPS:
        return [reply[i] or "" for i in range(len(trajectories))]
    return [reply[first[p]] or "" for p in prompts]


class ReplyJournal:
    """The replies of a long setup so far, one JSON line per trajectory, so that an
    interrupted ``bitnav eval qa`` continues where it stopped (text history on the 1,050
    random trajectories takes over an hour on 2 cores).

    The first line is a digest of everything a reply depends on (the trajectories, the
    queries, the setup, the model and the decoding); a journal with another digest belongs to
    another run and is started afresh, so replies of two runs are never mixed. A last line
    cut short by a crash is ignored. The caller removes the journal once the result is written.
    """

    def __init__(self, path: str | os.PathLike, key: dict):
        self.path = Path(path)
        self.digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()

    def load(self) -> dict[int, dict[str, str]]:
        """Replies already in the journal, by trajectory index (empty if none or another run's)."""
        if not self.path.is_file():
            return {}
        lines = self.path.read_text().splitlines()
        try:
            if not lines or json.loads(lines[0]).get("digest") != self.digest:
                log.warning("%s: a reply journal of another run; starting afresh", self.path)
                return {}
        except (json.JSONDecodeError, AttributeError):
            return {}
        done = {}
        for line in lines[1:]:
            try:
                row = json.loads(line)
                done[int(row["index"])] = dict(row["replies"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                break  # a line cut short: everything before it stands
        return done

    def start(self, done: dict[int, dict[str, str]]) -> None:
        """Rewrite the journal with its header and the replies kept (drops a torn last line)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "w") as f:
            f.write(json.dumps({"digest": self.digest}) + "\n")
            for i, r in sorted(done.items()):
                f.write(json.dumps({"index": i, "replies": r}) + "\n")

    def add(self, index: int, replies: dict[str, str]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps({"index": index, "replies": replies}) + "\n")
            f.flush()
            os.fsync(f.fileno())


@torch.no_grad()
def ask_shared_prefix(tlm: TrajectoryLM, trajectories: Sequence[np.ndarray], queries: Sequence[str], setup: str,
                      max_new_tokens: int = MAX_NEW_TOKENS, progress: bool = True,
                      bf16: bool = False, journal: ReplyJournal | None = None) -> dict[str, list[str]]:
    """Replies to several queries per trajectory: their common prompt prefix prefilled once,
    then all the queries decoded together as one batch.

    The prompts of one trajectory differ only after the history (the question comes last),
    so the key/value cache of their longest common token prefix is computed once and
    expanded over the queries. Each query's own tokens follow the prefix after padding
    (masked), so positions stay contiguous; greedy decoding then gives the replies of
    separate generation (``tests/test_align.py`` checks it). This is what makes the
    text-history setup affordable on a CPU. ``journal``: keep each trajectory's replies as
    they come and reuse those of an interrupted run (:class:`ReplyJournal`).
    """
    from transformers import DynamicCache

    tok, model = tlm.lm.tokenizer, tlm.lm.model
    out: dict[str, list[str]] = {q: [] for q in queries}
    done = journal.load() if journal is not None else {}
    done = {i: r for i, r in done.items() if i < len(trajectories) and set(r) == set(queries)}
    if journal is not None:
        journal.start(done)
        if done:
            log.info("%s: %d of %d trajectories answered before; going on", journal.path, len(done), len(trajectories))
    for i, traj in enumerate(tqdm(trajectories, desc=f"{setup}/shared-prefix", unit="traj", disable=not progress)):
        if i in done:
            for q in queries:
                out[q].append(done[i][q])
            continue
        ids = [tok(tlm.format_prompt(user_text(setup, get_query(q).question, actions=traj)),
                   add_special_tokens=False)["input_ids"] for q in queries]
        n = 0
        while all(len(x) > n + 1 for x in ids) and len({x[n] for x in ids}) == 1:
            n += 1
        width = max(len(x) - n for x in ids)
        rows = [x[:n] + [tlm.pad_id] * (width - len(x) + n) + x[n:] for x in ids]  # (Q, n + width)
        mask = [[1] * n + [0] * (width - len(x) + n) + [1] * (len(x) - n) for x in ids]
        with tlm._autocast(bf16):
            prefix = model(input_ids=torch.tensor([ids[0][:n]], device=tlm.device), use_cache=True)
            kv = [(layer.keys, layer.values) for layer in prefix.cache.layers]
            cache = DynamicCache([(k.expand(len(ids), *k.shape[1:]), v.expand(len(ids), *v.shape[1:]))
                                  for k, v in kv], config=model.config)
            gen = model.generate(input_ids=torch.tensor(rows, device=tlm.device),
                                 attention_mask=torch.tensor(mask, device=tlm.device), cache=cache,
                                 do_sample=False, max_new_tokens=max_new_tokens, pad_token_id=tlm.pad_id)
        replies = {q: tok.decode(g[n + width:].cpu(), skip_special_tokens=True).strip() for q, g in zip(queries, gen)}
        for q in queries:
            out[q].append(replies[q])
        if journal is not None:
            journal.add(i, replies)
    return out


def score(query: str, trajectories, replies, bins=BINS) -> dict:
    """Accuracy overall, per length bin and per answer class; ties (q2) count any tied
    answer as right, and a trajectory's class is its canonical answer.

    Returns ``overall``, ``n``, ``unparsed``, ``tie_rate``, one key per bin, ``per_class``
    (``{answer: {"accuracy", "n"}}``), ``balanced`` (mean of the per-class accuracies) and
    ``confusion`` (``labels`` and ``matrix``: rows the canonical answer, columns the parsed
    reply, the last column unparsed replies).
    """
    canonical, correct = answers(query, trajectories)
    parsed = [parse_answer(query, r) for r in replies]
    right = np.array([p is not None and p in c for p, c in zip(parsed, correct)], dtype=float)
    lengths = np.array([len(t) for t in trajectories])
    res = {"overall": float(right.mean()), "n": int(len(right)),
           "unparsed": float(np.mean([p is None for p in parsed])),
           "tie_rate": float(np.mean([len(c) > 1 for c in correct]))}
    for lo, hi in bins:
        sel = (lengths >= lo) & (lengths < hi)
        if sel.any():
            res[bin_label(lo, hi)] = float(right[sel].mean())
    labels = list(get_query(query).choices)
    per_class = {}
    for c in labels:
        sel = np.array([k == c for k in canonical])
        if sel.any():
            per_class[c] = {"accuracy": float(right[sel].mean()), "n": int(sel.sum())}
    res["per_class"] = per_class
    res["balanced"] = float(np.mean([v["accuracy"] for v in per_class.values()]))
    col = {c: i for i, c in enumerate(labels)}
    matrix = np.zeros((len(labels), len(labels) + 1), dtype=int)
    for k, p in zip(canonical, parsed):
        matrix[col[k], col[p] if p is not None else len(labels)] += 1
    res["confusion"] = {"labels": labels, "columns": labels + ["unparsed"], "matrix": matrix.tolist()}
    return res


def evaluate_qa(models: TrajectoryLM | dict[str, TrajectoryLM], trajectories, queries=("q1", "q2"),
                setups=("bite", "no_history", "text_history"), batch_size: int = 16,
                max_new_tokens: int = MAX_NEW_TOKENS, progress: bool = True, bf16: bool = False,
                subsets: dict | None = None, bins=BINS, journal_key: tuple[Path, dict] | None = None) -> dict:
    """``accuracy[setup][query]`` plus per-trajectory correctness for the figures.

    Args:
        models: the model of each setup (``{"bite": tlm, "summary": tlm_summary}``; the
            setups without a token use any of them), or one model for every setup but
            ``summary``.
        bf16: every setup runs under bfloat16 autocast (the precision alignment trains in;
            on a CPU with AMX also 2-3x faster for the long text-history prefill).
        subsets: setup -> indices of the trajectories it answers (default all);
            ``per_item[setup]["index"]`` records them.
        bins: the length (step) bins of the table.
        journal_key: ``(path, key)`` of the text-history :class:`ReplyJournal` (resumable
            replies); the key must name everything the replies depend on besides the setup's
            trajectories and queries, which are added here.
    """
    models = models if isinstance(models, dict) else {"bite": models}
    any_model = next(iter(models.values()))
    acc, per_item = {}, {}
    for setup in setups:
        if setup in TOKEN_SETUPS and setup not in models:
            raise InputError(f"setup {setup!r} needs its projector (none was given)")
        tlm = models.get(setup, any_model)
        idx = list(range(len(trajectories))) if not subsets or setup not in subsets else list(subsets[setup])
        trajs = [trajectories[i] for i in idx]
        journal = None
        if journal_key is not None and setup == "text_history" and len(queries) > 1:
            key = dict(journal_key[1], setup=setup, queries=list(queries), max_new_tokens=max_new_tokens, bf16=bf16,
                       trajectories=hashlib.sha256(json.dumps([np.asarray(t).tolist() for t in trajs]).encode())
                       .hexdigest())
            journal = ReplyJournal(journal_key[0], key)
        shared = (ask_shared_prefix(tlm, trajs, queries, setup, max_new_tokens, progress, bf16=bf16, journal=journal)
                  if setup == "text_history" and len(queries) > 1 else None)
        per_item[setup] = {"index": idx}
        for query in queries:
            replies = shared[query] if shared else ask(tlm, trajs, query, setup, batch_size,
                                                       max_new_tokens, progress, bf16)
            acc.setdefault(setup, {})[query] = score(query, trajs, replies, bins)
            _, correct = answers(query, trajs)
            per_item[setup][query] = [
                bool((p := parse_answer(query, r)) is not None and p in c) for r, c in zip(replies, correct)]
            per_item[setup][query + "_replies"] = replies[:20]
            log.info("%s %s: %.3f (balanced %.3f)", setup, query, acc[setup][query]["overall"],
                     acc[setup][query]["balanced"])
    return {"accuracy": acc, "per_item": per_item}


def token_counts(tokenizer, format_prompt, query: str, steps: Sequence[int], seed: int = 0) -> dict:
    """Prompt tokens of each setup after ``t`` steps of a random trajectory, for each t.

    ``format_prompt`` chat-formats a user turn for the tokenizer in question.
    """
    acts = random_trajectories(1, seed, max(steps), max(steps))[0]
    q = get_query(query)
    out = {}
    for setup in SETUPS:
        out[setup] = [len(tokenizer(format_prompt(user_text(setup, q.question, actions=acts[:t])),
                                    add_special_tokens=False)["input_ids"]) for t in steps]
    return out


@torch.no_grad()
def prefill_latency(tlm: TrajectoryLM, actions, query: str = "q1", repeats: int = 3) -> dict:
    """Wall time of one prefill (forward over the prompt) for each setup, best of ``repeats``."""
    import time

    q = get_query(query)
    res = {}
    for setup in SETUPS:
        prompt = tlm.format_prompt(user_text(setup, q.question, actions=actions))
        ids = torch.tensor([tlm.lm.tokenizer(prompt, add_special_tokens=False)["input_ids"]], device=tlm.device)
        e = tlm.trajectory_vectors([actions]) if setup in TOKEN_SETUPS else None
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            if e is not None:
                with tlm.injector.inject(e):
                    tlm.lm.model(input_ids=ids)
            else:
                tlm.lm.model(input_ids=ids)
            best = min(best, time.perf_counter() - t0)
        res[setup] = {"tokens": int(ids.shape[1]), "seconds": best}
    return res
