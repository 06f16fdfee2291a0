"""The navigator table's rows that need no language model: the last action alone, and the path expert.

Every navigator prompt ends with the last action taken ("[Action 12] turn left"). R2R's
actions come in runs (a right angle is six 15-degree turns, a corridor many forward steps),
so the last action predicts much of the next one, and a model can score well open loop by
learning that and nothing else. Two policies that read nothing but the last action, fitted
on the R2R train decisions (the follower's actions), are the baselines of that shortcut:

- ``repeat last action``: the last action again; at the first decision the commonest first
  action of the train episodes.
- ``last-action bigram, balanced rule``: argmax over a of P(a | last) / P(a), the balanced
  rule of :func:`bitnav.evaluation.navigation.prior_corrected` applied to the bigram (at the
  first decision, P(a | start) / P(a)).

Both are scored open loop on the navigators' decisions (official history) and run closed loop
in free space, as :func:`bitnav.evaluation.navigation.closed_loop` runs a navigator.

Beside them, a ceiling that is no navigator: the path expert
(:class:`bitnav.data.navigation.PathExpert`), which knows the episode's path and steers the
follower along what is left of it. Open loop it shows how far two good executors of one path
agree decision by decision; closed loop, what free space allows.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..data.navigation import NavEpisode, PathExpert, decision_steps, rollout, step_limit
from ..errors import InputError
from .navigation import classification_report, closed_loop_row, closed_loop_summary

ACTION_PRIOR_POLICIES = ("repeat last action", "last-action bigram, balanced rule")
_START = 4  # the "last action" of the first decision


def fit_action_bigram(train: Sequence[NavEpisode]) -> np.ndarray:
    """Counts (5, 4) of the next action given the last one (rows 0-3: action ids; row 4:
    the start of an episode), over every decision of ``train``."""
    if not train:
        raise InputError("the action-prior baselines need train episodes")
    counts = np.zeros((5, 4))
    for ep in train:
        last = np.concatenate([[_START], ep.actions[:-1]]).astype(np.int64)
        np.add.at(counts, (last, ep.actions.astype(np.int64)), 1.0)
    return counts


def policy_table(counts: np.ndarray, policy: str) -> np.ndarray:
    """The action each policy takes after each last action (5,) (index 4: the start)."""
    if policy == "repeat last action":
        return np.concatenate([np.arange(4), [counts[_START].argmax()]])
    if policy == "last-action bigram, balanced rule":
        prior = counts.sum(0) / counts.sum()
        cond = counts / np.maximum(counts.sum(1, keepdims=True), 1.0)
        return (cond / np.maximum(prior, 1e-12)[None]).argmax(1)
    raise InputError(f"unknown action-prior policy {policy!r} (choose from {', '.join(ACTION_PRIOR_POLICIES)})")


def run_policy(table: np.ndarray, ep: NavEpisode, max_ratio: float = 2.0) -> list[int]:
    """The policy's own actions from the start until it stops or has taken ``max_ratio`` x
    the official number of actions."""
    return rollout(lambda taken: table[taken[-1] if taken else _START], step_limit(ep, max_ratio))


def last_actions(episodes: Sequence[NavEpisode], ep_idx, t) -> np.ndarray:
    """The official action before each decision (4 at an episode's first decision)."""
    return np.array([episodes[e].actions[s - 1] if s > 0 else _START for e, s in zip(ep_idx, t)], dtype=np.int64)


def share_repeating_last(episodes: Sequence[NavEpisode], ep_idx, t, pred: np.ndarray) -> float:
    """The share of decisions after the first whose choice is the last official action."""
    last = last_actions(episodes, ep_idx, t)
    later = last != _START
    return float((np.asarray(pred)[later] == last[later]).mean()) if later.any() else float("nan")


def action_prior_baselines(train: Sequence[NavEpisode], test: Sequence[NavEpisode],
                           loop_episodes: Sequence[NavEpisode] = (), max_ratio: float = 2.0) -> dict[str, dict]:
    """``{policy: {"open_loop": classification_report, "closed_loop": ...}}`` of both policies
    on ``test`` (every decision, official history) and ``loop_episodes`` (free space)."""
    counts = fit_action_bigram(train)
    ep_idx, t, y = decision_steps(list(test))
    last = last_actions(test, ep_idx, t)
    out = {}
    for policy in ACTION_PRIOR_POLICIES:
        table = policy_table(counts, policy)
        res = {"open_loop": classification_report(y, table[last], t), "table": [int(a) for a in table]}
        res["open_loop"]["repeats_last"] = share_repeating_last(test, ep_idx, t, table[last])
        if loop_episodes:
            rows = [closed_loop_row(ep, run_policy(table, ep, max_ratio)) for ep in loop_episodes]
            res["closed_loop"] = closed_loop_summary(rows, max_ratio, policy)
        out[policy] = res
    return out


def path_expert_ceiling(test: Sequence[NavEpisode], loop_episodes: Sequence[NavEpisode] = (),
                        max_ratio: float = 2.0) -> dict:
    """The path expert on ``test`` (open loop: its action at every official state) and
    ``loop_episodes`` (closed loop: its own actions), in the navigators' figures."""
    ep_idx, t, y = decision_steps(list(test))
    pred = np.empty_like(y)
    i = 0
    for ep in test:  # decisions come in episode order; the expert's progress only grows
        expert = PathExpert(ep.actions)
        for s in range(len(ep.actions)):
            pred[i] = expert.next_action(ep.actions[:s])
            i += 1
    res = {"open_loop": classification_report(y, pred, t)}
    res["open_loop"]["repeats_last"] = share_repeating_last(test, ep_idx, t, pred)
    if loop_episodes:
        rows = [closed_loop_row(ep, rollout(PathExpert(ep.actions).next_action, step_limit(ep, max_ratio)))
                for ep in loop_episodes]
        res["closed_loop"] = closed_loop_summary(rows, max_ratio, "path expert")
    return res


__all__ = ["ACTION_PRIOR_POLICIES", "action_prior_baselines", "fit_action_bigram", "last_actions", "policy_table",
           "path_expert_ceiling", "run_policy", "share_repeating_last"]
