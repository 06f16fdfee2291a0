"""The summary read-out's targets against an explicit loop over actions, and its training term."""

import math

import numpy as np

from bitnav.data.procedural import random_trajectories
from bitnav.losses.summary import POSITION_SCALE_M, summary_targets
from bitnav.models.config import EncoderConfig
from bitnav.models.encoder import TrajectoryEncoder

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3


def loop_summary(actions, step=0.25, turn_deg=15.0):
    """Dead reckoning by hand: the reference for the targets."""
    x = y = theta = 0.0
    counts = {FORWARD: 0, LEFT: 0, RIGHT: 0}
    for a in actions:
        if a == FORWARD:
            x += step * math.cos(theta)
            y += step * math.sin(theta)
        elif a == LEFT:
            theta += math.radians(turn_deg)
        elif a == RIGHT:
            theta -= math.radians(turn_deg)
        if a in counts:
            counts[a] += 1
    n = len(actions)
    return [x / POSITION_SCALE_M, y / POSITION_SCALE_M, math.sin(theta), math.cos(theta),
            counts[FORWARD] / n, counts[LEFT] / n, counts[RIGHT] / n]


def test_targets_match_an_explicit_loop_with_padding_and_stops():
    trajs = random_trajectories(12, seed=3, min_length=3, max_length=40)
    trajs = [np.append(t, STOP) if i % 2 else t for i, t in enumerate(trajs)]  # some end with stop
    trajs.append(np.array([LEFT] * 12))  # turned on the spot to face behind, never moved
    model = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=8, head_hidden=8, embed_dim=4))
    x, lengths = model.featurize(trajs)  # padded to the longest
    got = summary_targets(x, lengths).numpy()
    want = np.array([loop_summary(list(t)) for t in trajs])
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_end_pose_readout_is_asked_for_the_end_pose_alone():
    """A 4-wide read-out (summary_targets="end_pose") is scored on x, y, sin, cos of the end:
    the loss is the mean squared error against those four columns of the loop above."""
    import pytest
    import torch

    from bitnav.errors import InputError
    from bitnav.losses.summary import SUMMARY_TARGET_SETS, summary_regression_loss
    from bitnav.training.config import TrainConfig

    trajs = random_trajectories(8, seed=5, min_length=3, max_length=30)
    model = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=8, head_hidden=8, embed_dim=4))
    x, lengths = model.featurize(trajs)
    z = torch.randn(len(trajs), 4)
    readout = torch.nn.Linear(4, len(SUMMARY_TARGET_SETS["end_pose"]))
    want = np.array([loop_summary(list(t))[:4] for t in trajs])
    expected = float(((readout(z).detach().numpy() - want) ** 2).mean())
    assert abs(summary_regression_loss(readout, z, x, lengths).item() - expected) < 1e-5
    with pytest.raises(InputError, match="summary_targets"):
        TrainConfig(data="x.parquet", summary_targets="heading")


def loop_heading_class(actions, n=24):
    """The end heading by hand: net left turns minus right turns, modulo a circle."""
    net = sum(1 for a in actions if a == LEFT) - sum(1 for a in actions if a == RIGHT)
    return net % n


def test_heading_class_targets_match_a_turn_count_with_a_circle_and_behind():
    """``heading_class``: the class is the net turn count mod 24, checked on random
    trajectories, a full circle (class 0), facing behind (12) and one right turn (23); the
    loss is the cross-entropy of a 24-way read-out (scaled logits) against those classes."""
    import torch

    from bitnav.losses.summary import (
        HEADING_CLASSES,
        HEADING_LOGIT_SCALE,
        heading_classes,
        readout_width,
        summary_readout_loss,
    )

    trajs = random_trajectories(20, seed=7, min_length=3, max_length=60)
    trajs += [np.array([LEFT] * 24 + [FORWARD]), np.array([FORWARD] + [RIGHT] * 12), np.array([RIGHT, STOP]),
              np.array([LEFT] * 30 + [RIGHT] * 6)]
    model = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=8, head_hidden=8, embed_dim=4))
    x, lengths = model.featurize(trajs)
    want = np.array([loop_heading_class(list(t)) for t in trajs])
    assert want[-4:].tolist() == [0, 12, 23, 0]
    np.testing.assert_array_equal(heading_classes(x, lengths).numpy(), want)
    assert readout_width("heading_class") == HEADING_CLASSES == 24 and readout_width("end_pose") == 4
    readout = torch.nn.Linear(4, 24)
    z = torch.randn(len(trajs), 4)
    logits = HEADING_LOGIT_SCALE * readout(z).detach().numpy()
    logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    expected = -float(np.mean(logp[np.arange(len(trajs)), want]))
    assert abs(summary_readout_loss("heading_class", readout, z, x, lengths).item() - expected) < 1e-5
