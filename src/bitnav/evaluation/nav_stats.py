"""How sure a difference between two navigators is: a paired bootstrap over episodes.

Every row of a ``bitnav eval nav`` result is scored on the same held-out decisions, so two
rows are compared decision for decision. The decisions of one episode are not independent
(a turn run, the one stop at its end), so the resampling unit is the episode: each of
``resamples`` draws takes the episodes with replacement, and both rows are scored on that same
draw. The interval is the percentile interval of the difference ``row - reference``.

A draw is a vector of episode multiplicities, so its figures come from per-episode counts
(balanced accuracy, stop F1) and from per-decision weights (stop average precision), never
from copying decisions; ``tests/test_nav_stats.py`` checks both against the figures of
:mod:`bitnav.evaluation.navigation` on the decisions copied out.

A row keeps what this needs in ``open_loop["predictions"]`` (:func:`prediction_record`):
its argmax actions, those of the balanced rule, and p(stop), beside the result's
``decisions`` (:func:`decision_record`: the official actions and how many decisions each
episode has).
"""

from __future__ import annotations

import numpy as np

from ..data.navigation import NAV_IDS
from ..errors import InputError
from ..features.actions import STOP

METRICS = ("balanced", "stop F1", "balanced (balanced rule)", "stop AP")


def encode_actions(actions) -> str:
    """Action ids (each one digit, 0-3) as one string: compact in JSON."""
    a = np.asarray(actions, dtype=np.int64)
    if a.size and (a.min() < 0 or a.max() > 9):
        raise ValueError("action ids must be single digits")
    return "".join(map(str, a.tolist()))


def decode_actions(s: str) -> np.ndarray:
    return np.frombuffer(s.encode("ascii"), dtype=np.uint8).astype(np.int64) - ord("0")


def decision_record(ep_idx: np.ndarray, y: np.ndarray) -> dict:
    """The decisions every row is scored on (in episode order): official actions, count per episode."""
    ep_idx = np.asarray(ep_idx)
    if len(ep_idx) and np.any(np.diff(ep_idx) < 0):
        raise ValueError("decisions must be in episode order")
    return {"labels": encode_actions(y), "per_episode": np.bincount(ep_idx).astype(int).tolist() if len(ep_idx) else []}


def prediction_record(pred: np.ndarray, p_stop: np.ndarray | None = None, pred_balanced: np.ndarray | None = None) -> dict:
    """A row's decisions as :func:`paired_differences` reads them: action strings
    (:func:`encode_actions`) and p(stop) to 4 decimals, space-separated (:func:`decode_scores`)."""
    out = {"argmax": encode_actions(pred)}
    if pred_balanced is not None:
        out["balanced_rule"] = encode_actions(pred_balanced)
    if p_stop is not None:  # one line of text, not a JSON list of a line a number
        out["p_stop"] = " ".join(f"{v:.4f}" for v in np.asarray(p_stop, dtype=np.float64))
    return out


def decode_scores(s: str) -> np.ndarray:
    return np.array(s.split(), dtype=np.float64)


def _episode_counts(y: np.ndarray, pred: np.ndarray, episode: np.ndarray, n_episodes: int) -> np.ndarray:
    """(E, 11): per class (NAV_IDS order) the decisions and the right ones, then stop TP,
    predicted stops, true stops."""
    cols = []
    for a in NAV_IDS:
        cols.append(np.bincount(episode, weights=(y == a), minlength=n_episodes))
        cols.append(np.bincount(episode, weights=(y == a) & (pred == a), minlength=n_episodes))
    cols.append(np.bincount(episode, weights=(y == STOP) & (pred == STOP), minlength=n_episodes))
    cols.append(np.bincount(episode, weights=(pred == STOP), minlength=n_episodes))
    cols.append(np.bincount(episode, weights=(y == STOP), minlength=n_episodes))
    return np.stack(cols, 1)


def _from_counts(c: np.ndarray) -> dict[str, np.ndarray]:
    """Balanced accuracy and stop F1 of summed counts (..., 11) (a class absent from a draw is left out)."""
    n, k = c[..., 0:8:2], c[..., 1:8:2]
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.where(n > 0, k / np.where(n > 0, n, 1), np.nan)
        balanced = np.nanmean(recall, axis=-1)
        tp, pp, ts = c[..., 8], c[..., 9], c[..., 10]
        f1 = np.where(pp + ts > 0, 2 * tp / np.where(pp + ts > 0, pp + ts, 1), 0.0)
    return {"balanced": balanced, "stop F1": f1}


def row_figures(y: np.ndarray, episode: np.ndarray, predictions: dict, weights: np.ndarray | None = None) -> dict:
    """The figures of :data:`METRICS` for one row, each decision weighted by its episode's
    multiplicity ``weights`` (E,) (None: every episode once). A metric the row cannot give is NaN."""
    n_ep = int(episode.max()) + 1 if len(episode) else 0
    w = np.ones(n_ep) if weights is None else np.asarray(weights, dtype=np.float64)
    return {m: float(v[0]) for m, v in _draw_figures(y, episode, predictions, w[None]).items()}


def _draw_figures(y, episode, predictions: dict, draws: np.ndarray) -> dict[str, np.ndarray]:
    """The figures of :data:`METRICS` for every draw (B, E) of episode multiplicities at once
    (AP one draw at a time)."""
    from sklearn.metrics import average_precision_score

    n_ep = draws.shape[1]
    out = {}
    arg = _from_counts(draws @ _episode_counts(y, decode_actions(predictions["argmax"]), episode, n_ep))
    out["balanced"], out["stop F1"] = arg["balanced"], arg["stop F1"]
    rule = predictions.get("balanced_rule")
    out["balanced (balanced rule)"] = _from_counts(draws @ _episode_counts(y, decode_actions(rule), episode, n_ep))[
        "balanced"] if rule else np.full(len(draws), np.nan)
    is_stop = y == STOP
    if not predictions.get("p_stop"):
        out["stop AP"] = np.full(len(draws), np.nan)
    else:
        p = decode_scores(predictions["p_stop"])
        out["stop AP"] = np.array([average_precision_score(is_stop, p, sample_weight=d[episode])
                                   if (is_stop & (d[episode] > 0)).any() else np.nan for d in draws])
    return out


def paired_differences(result: dict, reference: str | None = None, resamples: int = 1000, seed: int = 0,
                       level: float = 0.95) -> dict | None:
    """Each row of ``result`` (a ``bitnav eval nav`` result) against ``reference``: the
    difference ``row - reference`` of every metric, with its percentile interval over
    ``resamples`` paired draws of the episodes. ``reference`` None: the first ``bite`` row, else
    the first row. Rows (navigators, the linear floor, the last-action baselines) without
    predictions are left out;
    None where fewer than two rows have them."""
    dec = result.get("decisions")
    rows = {name: r["open_loop"]["predictions"] for name, r in result.get("setups", {}).items()
            if (r.get("open_loop") or {}).get("predictions")}
    for kind, r in ((result.get("linear_floor") or {}).get("results") or {}).items():
        if r.get("predictions"):
            rows[f"linear floor: {kind}"] = r["predictions"]
    for policy, r in (result.get("action_prior") or {}).items():
        if (r.get("open_loop") or {}).get("predictions"):
            rows[f"baseline: {policy}"] = r["open_loop"]["predictions"]
    if not dec or len(rows) < 2:
        if reference is not None:
            raise InputError("--versus needs at least two rows scored with their predictions (results of this version "
                             "of `bitnav eval nav`)")
        return None
    if reference is None:
        reference = next((n for n, r in result["setups"].items() if r.get("setup") == "bite" and n in rows), next(iter(rows)))
    if reference not in rows:
        raise InputError(f"--versus {reference!r} is not a row with predictions (choose from {', '.join(rows)})")
    y = decode_actions(dec["labels"])
    per = np.asarray(dec["per_episode"], dtype=np.int64)
    episode = np.repeat(np.arange(len(per)), per)
    for name, pr in rows.items():
        if len(pr["argmax"]) != len(y):
            raise InputError(f"row {name!r} has {len(pr['argmax'])} predictions for {len(y)} decisions")
    rng = np.random.default_rng(seed)
    draws = rng.multinomial(len(per), np.full(len(per), 1.0 / len(per)), size=resamples).astype(np.float64)
    ref_point = row_figures(y, episode, rows[reference])
    ref_draws = _draw_figures(y, episode, rows[reference], draws)
    lo_q, hi_q = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    out = {"reference": reference, "episodes": int(len(per)), "decisions": int(len(y)), "resamples": resamples,
           "level": level, "seed": seed, "rows": {}}
    for name, pr in rows.items():
        if name == reference:
            continue
        point, d = row_figures(y, episode, pr), _draw_figures(y, episode, pr, draws)
        out["rows"][name] = {}
        for m in METRICS:
            diff = d[m] - ref_draws[m]
            ok = np.isfinite(diff)
            lo, hi = (np.percentile(diff[ok], [lo_q, hi_q]) if ok.any() else (np.nan, np.nan))
            out["rows"][name][m] = {"value": point[m], "reference": ref_point[m], "difference": point[m] - ref_point[m],
                                    "low": float(lo), "high": float(hi),
                                    "share_above": float((diff[ok] > 0).mean()) if ok.any() else float("nan")}
    return out


def differences_table(diff: dict) -> str:
    """The Markdown table of :func:`paired_differences`: ``difference [low, high]`` per metric."""
    head = ["row", *[f"{m} - reference" for m in METRICS]]
    lines = [f"Paired differences from **{diff['reference']}** (row minus reference; "
             f"{int(100 * diff['level'])}% interval of {diff['resamples']:,} draws of the {diff['episodes']} episodes, "
             "both rows on each draw; an interval that holds 0 is no difference):", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def cell(v: dict) -> str:
        if not np.isfinite(v["difference"]):
            return "-"
        return f"{v['difference']:+.3f} [{v['low']:+.3f}, {v['high']:+.3f}]"

    for name, r in diff["rows"].items():
        lines.append("| " + " | ".join([name, *[cell(r[m]) for m in METRICS]]) + " |")
    return "\n".join(lines) + "\n"
