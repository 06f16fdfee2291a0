import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bitnav.data.augment import AugmentConfig, augment_group, compose, decompose, length_cap
from bitnav.features import integrate_actions

# Paths like the follower's: runs of forward steps between turns, ending with STOP.
run = st.tuples(st.integers(-6, 6), st.integers(1, 12))
path_st = st.lists(run, min_size=1, max_size=10).map(
    lambda runs: [a for k, n in runs for a in ([2] * k if k > 0 else [3] * -k) + [1] * n] + [0])


def _end(actions):
    s = integrate_actions(actions)
    return s.c[-1], s.theta[-1]


@settings(max_examples=2000, deadline=None)
@given(path_st, st.integers(0, 2**31 - 1))
def test_group_invariants(source, seed):
    cfg = AugmentConfig()
    group = augment_group(source, cfg, np.random.default_rng(seed))
    assert len(group) == cfg.variants
    assert group[0][0] == source and group[0][1] == []  # variant 0 is the source, untouched
    assert len({tuple(a) for a, _ in group}) == cfg.variants  # all distinct
    c0, th0 = _end(source)
    cap = length_cap(len(source), cfg)
    assert cap <= max(len(source), cfg.max_length) and cap >= min(math.ceil(1.25 * len(source)), cfg.max_length)
    for actions, ops in group[1:]:
        c, th = _end(actions)
        assert np.abs(c - c0).max() < 1e-6  # same end position
        assert abs(math.sin(th - th0)) < 1e-9 and math.cos(th - th0) > 0  # same end heading
        assert len(actions) <= cap and actions[-1] == 0 and 0 not in actions[:-1]
        assert ops


@settings(max_examples=300, deadline=None)
@given(path_st, st.integers(0, 1000))
def test_deterministic_for_a_seed(source, seed):
    a = augment_group(source, AugmentConfig(), np.random.default_rng(seed))
    b = augment_group(source, AugmentConfig(), np.random.default_rng(seed))
    assert a == b


@settings(max_examples=300, deadline=None)
@given(path_st)
def test_decompose_compose_round_trip_keeps_the_endpoint(source):
    steps, k, stop = decompose(source)
    rebuilt = compose(steps, k, stop, np.random.default_rng(0))
    c0, th0 = _end(source)
    c1, th1 = _end(rebuilt)
    np.testing.assert_allclose(c1, c0, atol=1e-9)
    assert abs(math.sin(th1 - th0)) < 1e-9


def test_free_end_heading_keeps_the_position():
    src = [1, 1, 2, 2, 2, 1, 1, 2, 2, 0]
    group = augment_group(src, AugmentConfig(keep_end_heading=False), np.random.default_rng(1))
    c0, _ = _end(src)
    for a, _ in group:
        np.testing.assert_allclose(_end(a)[0], c0, atol=1e-9)
