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

import logging
import re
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


@torch.no_grad()
def ask_shared_prefix(tlm: TrajectoryLM, trajectories: Sequence[np.ndarray], queries: Sequence[str], setup: str,
                      max_new_tokens: int = MAX_NEW_TOKENS, progress: bool = True,
                      bf16: bool = False) -> dict[str, list[str]]:
    """Replies to several queries per trajectory: their common prompt prefix prefilled once,
    then all the queries decoded together as one batch.

    The prompts of one trajectory differ only after the history (the question comes last),
    so the key/value cache of their longest common token prefix is computed once and
    expanded over the queries. Each query's own tokens follow the prefix after padding
    (masked), so positions stay contiguous; greedy decoding then gives the replies of
    separate generation (``tests/test_align.py`` checks it). This is what makes the
    text-history setup affordable on a CPU.
    """
    from transformers import DynamicCache

    tok, model = tlm.lm.tokenizer, tlm.lm.model
    out: dict[str, list[str]] = {q: [] for q in queries}
    for traj in tqdm(trajectories, desc=f"{setup}/shared-prefix", unit="traj", disable=not progress):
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
        for q, g in zip(queries, gen):
            out[q].append(tok.decode(g[n + width:].cpu(), skip_special_tokens=True).strip())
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
                subsets: dict | None = None, bins=BINS) -> dict:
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
        shared = (ask_shared_prefix(tlm, trajs, queries, setup, max_new_tokens, progress, bf16=bf16)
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
