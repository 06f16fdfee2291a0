"""Trajectory question answering, Sec. IV-C: three setups side by side.

For every trajectory and query the model answers once, at the end of the trajectory:

- ``bite``: the prompt holds one ``<traj>`` token filled with the projected memory vector;
- ``no_history``: the question alone;
- ``text_history``: every past action spelled out before the question.

Answers are generated greedily and read by :func:`parse_answer`, which takes the choice
that appears first in the reply (``left`` is read as ``turn left`` for q2). Accuracy is
reported overall and per length bin (15-35, 35-55, 55-75, 75-100, 100-125, as Table I).
"""

from __future__ import annotations

import logging
import re
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..bridge.alignment import TrajectoryLM
from ..bridge.prompts import SETUPS, user_text
from ..data.procedural import random_trajectories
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
    """Generated replies of one setup to one query, one per trajectory."""
    q = get_query(query)
    replies = []
    order = np.argsort([len(t) for t in trajectories], kind="stable")  # similar prompt lengths together
    out: list[str | None] = [None] * len(trajectories)
    for s in tqdm(range(0, len(order), batch_size), desc=f"{setup}/{query}", unit="batch", disable=not progress):
        idx = order[s:s + batch_size]
        trajs = [trajectories[i] for i in idx]
        prompts = [tlm.format_prompt(user_text(setup, q.question, actions=t)) for t in trajs]
        e = tlm.trajectory_vectors(trajs) if setup == "bite" else None
        for i, r in zip(idx, tlm.generate(prompts, e, max_new_tokens=max_new_tokens, autocast_bf16=bf16)):
            out[i] = r
    replies = [r or "" for r in out]
    return replies


@torch.no_grad()
def ask_shared_prefix(tlm: TrajectoryLM, trajectories: Sequence[np.ndarray], queries: Sequence[str], setup: str,
                      max_new_tokens: int = MAX_NEW_TOKENS, progress: bool = True,
                      bf16: bool = False) -> dict[str, list[str]]:
    """Replies to several queries per trajectory, prefilling their common prompt prefix once.

    The prompts of one trajectory differ only after the history (the question comes
    last), so the key/value cache of their longest common token prefix is computed once
    and copied for each query; greedy decoding then gives the same replies as separate
    generation (``tests/test_align.py`` checks it). This is what makes the text-history
    setup affordable on a CPU.
    """
    import copy

    tok, model = tlm.lm.tokenizer, tlm.lm.model
    out: dict[str, list[str]] = {q: [] for q in queries}
    for traj in tqdm(trajectories, desc=f"{setup}/shared-prefix", unit="traj", disable=not progress):
        ids = [tok(tlm.format_prompt(user_text(setup, get_query(q).question, actions=traj)),
                   add_special_tokens=False)["input_ids"] for q in queries]
        n = 0
        while all(len(x) > n + 1 for x in ids) and len({x[n] for x in ids}) == 1:
            n += 1
        with tlm._autocast(bf16):
            prefix = model(input_ids=torch.tensor([ids[0][:n]], device=tlm.device), use_cache=True)
            cache = getattr(prefix, "past_key_values", None) or getattr(prefix, "cache", None)
            for q, x in zip(queries, ids):
                gen = model.generate(input_ids=torch.tensor([x], device=tlm.device), cache=copy.deepcopy(cache),
                                     do_sample=False, max_new_tokens=max_new_tokens, pad_token_id=tlm.pad_id)
                out[q].append(tok.decode(gen[0, len(x):].cpu(), skip_special_tokens=True).strip())
    return out


def score(query: str, trajectories, replies) -> dict:
    """Accuracy overall and per bin; ties (q2) count any tied answer as right."""
    _, correct = answers(query, trajectories)
    parsed = [parse_answer(query, r) for r in replies]
    right = np.array([p is not None and p in c for p, c in zip(parsed, correct)], dtype=float)
    lengths = np.array([len(t) for t in trajectories])
    res = {"overall": float(right.mean()), "n": int(len(right)),
           "unparsed": float(np.mean([p is None for p in parsed])),
           "tie_rate": float(np.mean([len(c) > 1 for c in correct]))}
    for lo, hi in BINS:
        sel = (lengths >= lo) & (lengths < hi)
        if sel.any():
            res[bin_label(lo, hi)] = float(right[sel].mean())
    return res


def evaluate_qa(tlm: TrajectoryLM, trajectories, queries=("q1", "q2"), setups=SETUPS, batch_size: int = 16,
                max_new_tokens: int = MAX_NEW_TOKENS, progress: bool = True, bf16: bool = False,
                subsets: dict | None = None) -> dict:
    """``accuracy[setup][query]`` plus per-trajectory correctness for the figures.

    ``bf16`` runs the batched setups under bfloat16 autocast (the precision alignment
    trains in). The text-history setup decodes one trajectory at a time on a shared prefix,
    where autocast's per-call weight casts cost more than they save, so it runs in float32.
    ``subsets`` maps a setup to the indices of the trajectories it answers (default all);
    ``per_item[setup]["index"]`` records them.
    """
    acc, per_item = {}, {}
    for setup in setups:
        idx = list(range(len(trajectories))) if not subsets or setup not in subsets else list(subsets[setup])
        trajs = [trajectories[i] for i in idx]
        shared = (ask_shared_prefix(tlm, trajs, queries, setup, max_new_tokens, progress, bf16=False)
                  if setup == "text_history" and len(queries) > 1 else None)
        per_item[setup] = {"index": idx}
        for query in queries:
            replies = shared[query] if shared else ask(tlm, trajs, query, setup, batch_size,
                                                       max_new_tokens, progress, bf16 and setup != "text_history")
            acc.setdefault(setup, {})[query] = score(query, trajs, replies)
            _, correct = answers(query, trajs)
            per_item[setup][query] = [
                bool((p := parse_answer(query, r)) is not None and p in c) for r, c in zip(replies, correct)]
            per_item[setup][query + "_replies"] = replies[:20]
            log.info("%s %s: %.3f", setup, query, acc[setup][query]["overall"])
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
        e = tlm.trajectory_vectors([actions]) if setup == "bite" else None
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
