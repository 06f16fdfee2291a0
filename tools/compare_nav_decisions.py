"""Does a `bitnav eval nav` run reproduce a committed one? Decision for decision, row for row.

    bitnav eval nav --skip-first 20 --episodes 20 --closed-loop 0 --turn-episodes 0 --localise 0 \
        --no-floor --json runs/nav/repro20.json
    python tools/compare_nav_decisions.py runs/nav/repro20.json docs/nav/paired120_text/nav.json \
        --md docs/nav/reproduce20.md --json docs/nav/reproduce20.json

The new run may hold the first k episodes of the reference's (its decisions are then the
first ones of the reference's records; checked). For every row the two share: the share of
decisions whose argmax and balanced-rule actions are the same, the largest and mean gap in
p(stop), and balanced accuracy and stop F1 of both on the new run's decisions. The figures are
recomputed from the records with scikit-learn, not read from either file, and the new run's are
checked against the figure it wrote. A row in bfloat16 scored on another CPU (bfloat16
instructions or their emulation) need not give the same decisions; a float32 row should.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from sklearn.metrics import balanced_accuracy_score, f1_score

from bitnav.errors import InputError
from bitnav.evaluation.nav_stats import decode_actions, decode_scores
from bitnav.features.actions import STOP
from bitnav.io import read_json, write_json, write_text


def _figures(y: np.ndarray, pred: np.ndarray) -> dict:
    return {"balanced": float(balanced_accuracy_score(y, pred)), "stop_f1": float(f1_score(y == STOP, pred == STOP))}


def compare(new: dict, ref: dict) -> dict:
    """Row by row, ``new``'s decisions against the same decisions of ``ref`` (both
    ``bitnav eval nav`` results, or merged ones, with their per-decision records)."""
    for name, r in (("the new result", new), ("the reference", ref)):
        if not (r.get("decisions") or {}).get("labels") or not isinstance(r.get("setups"), dict):
            raise InputError(f"{name} has no per-decision records (a `bitnav eval nav` result of session 30 on)")
    k = len(new.get("episode_ids", []))
    if k == 0 or new["episode_ids"] != ref.get("episode_ids", [])[:k]:
        raise InputError("the new result's episodes are not the first episodes of the reference's "
                         "(evaluate with the same --skip-first)")
    labels = new["decisions"]["labels"]
    n = len(labels)
    if labels != ref["decisions"]["labels"][:n]:
        raise InputError("the two results' official actions differ (another data folder?)")
    y = decode_actions(labels)
    rows = {}
    for name, row in new["setups"].items():
        if name not in ref["setups"]:
            continue
        a = row["open_loop"].get("predictions")
        b = ref["setups"][name]["open_loop"].get("predictions")
        if not a or not b:
            continue
        here, there = _figures(y, decode_actions(a["argmax"])), _figures(y, decode_actions(b["argmax"][:n]))
        if abs(here["balanced"] - row["open_loop"]["balanced"]) > 1e-6:
            raise InputError(f"{name}: its records do not give the balanced accuracy it reports")
        pa, pb = decode_scores(a["p_stop"]), decode_scores(b["p_stop"])[:n]
        rows[name] = {
            "precision": row.get("precision"), "reference_precision": ref["setups"][name].get("precision"),
            "alike_argmax": float(np.mean(decode_actions(a["argmax"]) == decode_actions(b["argmax"][:n]))),
            "alike_balanced_rule": float(np.mean(decode_actions(a["balanced_rule"]) == decode_actions(b["balanced_rule"][:n]))),
            "p_stop_gap_max": float(np.abs(pa - pb).max()), "p_stop_gap_mean": float(np.abs(pa - pb).mean()),
            "reference": {**there, "balanced_rule": _figures(y, decode_actions(b["balanced_rule"][:n]))["balanced"]},
            "here": {**here, "balanced_rule": _figures(y, decode_actions(a["balanced_rule"]))["balanced"]},
        }
    if not rows:
        raise InputError("the two results share no row with per-decision records")
    return {"episodes": k, "decisions": n, "stops": int((y == STOP).sum()), "rows": rows}


def table(res: dict) -> str:
    out = [f"{res['episodes']} episodes, {res['decisions']} decisions, {res['stops']} stops\n",
           "| row | precision | decisions alike (argmax / balanced rule) | p(stop) gap, max / mean | "
           "balanced: reference, here | stop F1: reference, here | balanced (rule): reference, here |",
           "|---|---|---|---|---|---|---|"]
    for name, r in res["rows"].items():
        ref, here = r["reference"], r["here"]
        out.append(f"| {name} | {r['precision']} | {r['alike_argmax']:.3f} / {r['alike_balanced_rule']:.3f} | "
                   f"{r['p_stop_gap_max']:.4f} / {r['p_stop_gap_mean']:.5f} | {ref['balanced']:.3f}, "
                   f"{here['balanced']:.3f} | {ref['stop_f1']:.3f}, {here['stop_f1']:.3f} | "
                   f"{ref['balanced_rule']:.3f}, {here['balanced_rule']:.3f} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("new", help="the `bitnav eval nav` result to check")
    p.add_argument("reference", help="the committed result (its first episodes are the new one's)")
    p.add_argument("--md", help="write the table here")
    p.add_argument("--json", help="write the comparison here")
    a = p.parse_args(argv)
    try:
        res = compare(read_json(a.new, "nav result"), read_json(a.reference, "nav result"))
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = table(res)
    print(text, end="")
    if a.md:
        write_text(a.md, text)
    if a.json:
        write_json(a.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
