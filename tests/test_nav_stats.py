"""The paired bootstrap of navigator rows, against the figures of the decisions copied out."""

import numpy as np
import pytest

from bitnav.data.navigation import NAV_IDS
from bitnav.errors import InputError
from bitnav.evaluation.nav_stats import (
    decision_record,
    decode_actions,
    differences_table,
    paired_differences,
    prediction_record,
    row_figures,
)
from bitnav.evaluation.navigation import classification_report, stop_ranking
from bitnav.features.actions import FORWARD, STOP, TURN_LEFT, TURN_RIGHT


def decisions(n_episodes=12, seed=0):
    """Episodes of 5-20 decisions: forwards and turns, then the stop."""
    rng = np.random.default_rng(seed)
    ys = [np.r_[rng.choice([FORWARD, FORWARD, TURN_LEFT, TURN_RIGHT], rng.integers(4, 20)), STOP]
          for _ in range(n_episodes)]
    episode = np.concatenate([np.full(len(y), i) for i, y in enumerate(ys)])
    return np.concatenate(ys), episode


def noisy(y, rng, keep):
    """Predictions that keep the official action with probability ``keep``, p(stop) that leans to the stops."""
    pred = np.where(rng.random(len(y)) < keep, y, rng.choice(NAV_IDS, len(y)))
    p_stop = np.clip(0.5 * (y == STOP) + 0.6 * rng.random(len(y)), 0, 1)
    return pred, p_stop


def test_the_weighted_figures_are_those_of_the_decisions_copied_out():
    y, episode = decisions()
    rng = np.random.default_rng(1)
    pred, p_stop = noisy(y, rng, 0.6)
    rule, _ = noisy(y, rng, 0.5)
    rec = prediction_record(pred, p_stop, rule)
    p_stop = np.round(p_stop, 4)  # as kept
    for weights in (None, rng.multinomial(12, np.full(12, 1 / 12)), np.r_[3, np.zeros(10), 2]):
        w = np.ones(12, dtype=int) if weights is None else np.asarray(weights, dtype=int)
        copied = np.concatenate([np.flatnonzero(episode == e).repeat(1) for e in range(12) for _ in range(w[e])])
        got = row_figures(y, episode, rec, weights)
        ref = classification_report(y[copied], pred[copied], np.zeros(len(copied)))
        assert got["balanced"] == pytest.approx(ref["balanced"])
        assert got["stop F1"] == pytest.approx(ref["stop"]["f1"])
        assert got["balanced (balanced rule)"] == pytest.approx(
            classification_report(y[copied], rule[copied], np.zeros(len(copied)))["balanced"])
        assert got["stop AP"] == pytest.approx(stop_ranking(y[copied] == STOP, p_stop[copied])["average_precision"])


def test_action_strings_and_the_decision_record_round_trip():
    y, episode = decisions(4)
    dec = decision_record(episode, y)
    assert np.array_equal(decode_actions(dec["labels"]), y) and sum(dec["per_episode"]) == len(y)
    assert dec["per_episode"] == [int((episode == e).sum()) for e in range(4)]
    with pytest.raises(ValueError, match="episode order"):
        decision_record(episode[::-1], y)


def result_with(rows: dict, y, episode, floor=None):
    setups = {name: {"setup": setup, "open_loop": {"predictions": rec}} for name, (setup, rec) in rows.items()}
    out = {"decisions": decision_record(episode, y), "setups": setups}
    if floor:
        out["linear_floor"] = {"results": {k: {"predictions": v} for k, v in floor.items()}}
    return out


def test_paired_differences_find_a_better_row_and_none_between_a_row_and_itself():
    y, episode = decisions(40)
    rng = np.random.default_rng(2)
    weak, strong = noisy(y, rng, 0.3), noisy(y, rng, 0.9)
    same = prediction_record(*weak, weak[0])
    res = result_with({"no_history": ("no_history", prediction_record(*strong, strong[0])),
                       "bite": ("bite", same), "bite again": ("bite", same)}, y, episode,
                      floor={"memory": prediction_record(weak[0], weak[1], weak[0])})
    d = paired_differences(res, resamples=300)
    assert d["reference"] == "bite"  # the first bite row, by default
    assert set(d["rows"]) == {"no_history", "bite again", "linear floor: memory"}
    for m, v in d["rows"]["bite again"].items():
        assert v["difference"] == 0 and v["low"] == 0 and v["high"] == 0, m  # paired: the same draws for both
    better = d["rows"]["no_history"]
    for m in ("balanced", "stop F1", "balanced (balanced rule)"):
        assert better[m]["low"] > 0 and better[m]["share_above"] > 0.97, m
        assert better[m]["low"] <= better[m]["difference"] <= better[m]["high"]
    assert better["balanced"]["value"] == pytest.approx(
        classification_report(y, strong[0], np.zeros(len(y)))["balanced"])
    floor = d["rows"]["linear floor: memory"]
    assert floor["balanced"]["difference"] == 0 and floor["balanced (balanced rule)"]["difference"] == 0
    no_rule = {**res, "setups": {**res["setups"], "bite": {"setup": "bite", "open_loop": {"predictions": prediction_record(*weak)}}}}
    floor = paired_differences(no_rule, resamples=50)["rows"]["linear floor: memory"]
    assert np.isnan(floor["balanced (balanced rule)"]["difference"])  # a reference without the rule
    table = differences_table(paired_differences(no_rule, resamples=50))
    assert "| linear floor: memory | +0.000 [+0.000, +0.000] | +0.000 [+0.000, +0.000] | - |" in table
    with pytest.raises(InputError, match="not a row with predictions"):
        paired_differences(res, "summary")
    assert paired_differences(result_with({"bite": ("bite", same)}, y, episode)) is None  # nothing to compare
