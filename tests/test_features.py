import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import motion_features_loop

from bitnav.errors import InputError
from bitnav.features import (
    FEATURE_SETS,
    feature_dim,
    integrate_actions,
    motion_features,
    motion_features_from_poses,
    motion_features_ragged,
    parse_action,
    parse_actions,
)

actions_st = st.lists(st.integers(0, 3), min_size=1, max_size=300)


@settings(max_examples=500, deadline=None)
@given(actions_st)
def test_7d_matches_step_by_step_reference(actions):
    np.testing.assert_allclose(motion_features(actions, dtype=np.float64), motion_features_loop(actions), atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.lists(actions_st, min_size=1, max_size=8), st.sampled_from(sorted(FEATURE_SETS)))
def test_ragged_equals_one_at_a_time(batch, fs):
    flat, offsets = motion_features_ragged(batch, fs, dtype=np.float64)
    for i, a in enumerate(batch):
        np.testing.assert_allclose(flat[offsets[i]:offsets[i + 1]], motion_features(a, fs, dtype=np.float64), atol=1e-9)


def test_feature_sets_are_the_papers_columns():
    a = [1, 2, 1, 3, 0]
    f7 = motion_features(a, "7d")
    assert f7.shape == (5, 7) and feature_dim("5d") == 5 and feature_dim("3d") == 3 and feature_dim("2d") == 2
    np.testing.assert_array_equal(motion_features(a, "5d"), f7[:, [0, 1, 4, 5, 6]])
    np.testing.assert_array_equal(motion_features(a, "2d"), f7[:, [5, 6]])
    f3 = motion_features(a, "3d")
    np.testing.assert_allclose(f3[:, 0], [0.25, 0, 0.25, 0, 0])  # delta_x: forward displacement
    np.testing.assert_array_equal(f3[:, 1:], f7[:, 2:4])
    # turn-left is +alpha, counter-clockwise: after a left turn forward moves to +y
    assert f7[2, 1] > 0 and math.isclose(f7[1, 4], math.radians(15), rel_tol=1e-6)


def test_step_length_and_turn_angle_are_parameters():
    from bitnav.features import Kinematics
    f = motion_features([2, 1], kin=Kinematics(step_length=1.0, turn_angle_deg=90.0), dtype=np.float64)
    np.testing.assert_allclose(f[1, :2], [0.0, 1.0], atol=1e-12)


def _poses_of(actions, x0, y0, th0, d=0.25, alpha=math.radians(15)):
    poses = [(x0, y0, th0)]
    x, y, th = x0, y0, th0
    for a in actions:
        if a == 1:
            x, y = x + d * math.cos(th), y + d * math.sin(th)
        elif a == 2:
            th += alpha
        elif a == 3:
            th -= alpha
        poses.append((x, y, math.atan2(math.sin(th), math.cos(th))))  # wrapped, as odometry reports it
    return np.array(poses)


@settings(max_examples=300, deadline=None)
@given(actions_st, st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi), st.sampled_from(sorted(FEATURE_SETS)))
def test_poses_give_the_same_features_as_ideal_actions(actions, x0, y0, th0, fs):
    poses = _poses_of(actions, x0, y0, th0)
    ideal = motion_features(actions, fs, dtype=np.float64)
    np.testing.assert_allclose(motion_features_from_poses(poses, actions, fs, dtype=np.float64), ideal, atol=1e-6)
    # without the actions, flags are inferred from motion; stop and forward differ by motion
    if fs != "7d_cmd":  # which reads the commands' own dead reckoning, so it needs them
        np.testing.assert_allclose(motion_features_from_poses(poses, None, fs, dtype=np.float64), ideal, atol=1e-6)


def test_poses_carry_slip_into_the_features():
    poses = np.array([[0, 0, 0], [0.1, 0.02, 0.0], [0.1, 0.02, 0.3]])  # a short, sliding forward step
    f = motion_features_from_poses(poses, [1, 2])
    np.testing.assert_allclose(f[0, :2], [0.1, 0.02], atol=1e-6)
    np.testing.assert_allclose(f[1, 4], 0.3, atol=1e-6)


@pytest.mark.parametrize("name,expected", [("forward", 1), ("MOVE_FORWARD", 1), ("turn-left", 2), ("TURN_LEFT", 2),
                                           ("turn_right", 3), ("right", 3), ("STOP", 0), (2, 2), ("3", 3)])
def test_action_names(name, expected):
    assert parse_action(name) == expected


@pytest.mark.parametrize("bad", [[4], [-1], ["jump"], [True], [1.5]])
def test_bad_actions_raise(bad):
    with pytest.raises(InputError):
        parse_actions(bad)


def test_empty_and_nonfinite_inputs_raise():
    with pytest.raises(InputError, match="empty"):
        motion_features([])
    with pytest.raises(InputError, match="empty"):
        motion_features_ragged([[1], []])
    with pytest.raises(InputError, match="not finite"):
        motion_features_from_poses([[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(InputError, match="unknown feature set"):
        motion_features([1], "4d")


def test_integrated_heading_is_exact_over_long_paths():
    st_ = integrate_actions([2] * 24 * 100 + [1])
    assert st_.theta[-2] == pytest.approx(2 * math.pi * 100)
    np.testing.assert_allclose(st_.c[-1], [0.25, 0.0], atol=1e-9)


def test_summary_vectors_against_a_loop():
    from reference import motion_features_loop

    from bitnav.features.summary import SUMMARY_DIM, summary_vectors

    rng = np.random.default_rng(5)
    trajs = [rng.choice([1, 1, 2, 3], size=n) for n in (1, 7, 40)]
    got = summary_vectors(trajs)
    assert got.shape == (3, SUMMARY_DIM)
    for t, row in zip(trajs, got):
        end = motion_features_loop(t)[-1]
        runs, prev = 0, None
        for a in t:
            runs += a in (2, 3) and a != prev
            prev = a
        ref = [end[0], end[1], end[2], end[3], (t == 1).sum(), (t == 2).sum(), (t == 3).sum(), runs,
               0.25 * (t == 1).sum()]
        np.testing.assert_allclose(row, ref, atol=1e-5)
