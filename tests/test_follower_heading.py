"""Real executions that end facing the way their source ends (``--same-end-heading``)."""

import numpy as np

from bitnav.data.follower import align_end_heading, follow_episode, follower_executions
from bitnav.data.procedural import random_trajectories
from bitnav.data.vlnce import load_episodes
from bitnav.features.motion import integrate_actions

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3


def heading_by_hand(actions):
    return (sum(a == LEFT for a in actions) - sum(a == RIGHT for a in actions)) % 24


def test_align_end_heading_adds_the_fewest_turns_and_moves_nothing():
    rng = np.random.default_rng(0)
    trajs = random_trajectories(30, seed=2, min_length=2, max_length=50)
    for i, t in enumerate(trajs):
        acts = np.append(t, STOP).astype(np.int8) if i % 2 else t.astype(np.int8)
        ref = np.append(rng.integers(1, 4, size=rng.integers(1, 40)), STOP).astype(np.int8)
        out = align_end_heading(acts, ref)
        body = acts[:-1] if acts[-1] == STOP else acts
        assert out[-1] == STOP and np.array_equal(out[:len(body)], body)
        added = out[len(body):-1]
        assert set(added.tolist()) <= {LEFT, RIGHT} and len(set(added.tolist())) <= 1
        d = (heading_by_hand(ref) - heading_by_hand(acts)) % 24
        assert len(added) == min(d, 24 - d) <= 12
        assert heading_by_hand(out) == heading_by_hand(ref)
        np.testing.assert_allclose(integrate_actions(out).c[-1], integrate_actions(acts).c[-1], atol=1e-9)
    same = np.array([FORWARD, LEFT, STOP], np.int8)
    assert np.array_equal(align_end_heading(same, same), same)


def test_executions_of_real_paths_share_the_source_end_heading(vlnce_root):
    episodes = load_episodes(vlnce_root, "val_unseen")[:15]
    specs = ["threshold-20", "greedy-wr1.0"]
    differ = 0
    for ep in episodes:
        ref = follow_episode(ep)
        plain = follower_executions(ep, specs, ref)
        aligned = follower_executions(ep, specs, ref, same_end_heading=True)
        differ += sum(heading_by_hand(a) != heading_by_hand(ref) for _, a in plain)
        assert all(heading_by_hand(a) == heading_by_hand(ref) for _, a in aligned)
    assert differ > 0  # the follower settings do end facing other ways without the option
