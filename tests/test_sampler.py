import numpy as np
import pytest

from bitnav.data.sampler import GroupBatchSampler


@pytest.mark.parametrize("buckets", [1, 4])
def test_every_batch_holds_whole_groups_and_an_epoch_covers_all(buckets):
    rng = np.random.default_rng(0)
    gid = np.repeat(np.arange(37), 10)[rng.permutation(370)]
    lengths = rng.integers(20, 130, size=370)
    s = GroupBatchSampler(gid, 6, seed=3, lengths=lengths, length_buckets=buckets, drop_last=False)
    seen = []
    for b in s.batches():
        groups, counts = np.unique(gid[b], return_counts=True)
        assert (counts == 10).all() and len(groups) <= 6
        seen += groups.tolist()
    assert sorted(seen) == list(range(37))
    full = GroupBatchSampler(gid, 6, seed=3)
    assert len(full) == 6 and all(len(np.unique(gid[b])) == 6 for b in full.batches())


def test_ranks_draw_disjoint_groups_and_match_one_process_with_accumulation():
    gid = np.repeat(np.arange(50), 10)
    one = list(GroupBatchSampler(gid, 6, seed=1).batches())
    r0 = list(GroupBatchSampler(gid, 6, seed=1, rank=0, world_size=2).batches())
    r1 = list(GroupBatchSampler(gid, 6, seed=1, rank=1, world_size=2).batches())
    assert len(r0) == len(r1) == len(one) // 2
    for s, (a, b) in enumerate(zip(r0, r1)):
        assert not set(gid[a]) & set(gid[b])
        assert np.array_equal(a, one[2 * s]) and np.array_equal(b, one[2 * s + 1])


def test_order_depends_on_seed_and_epoch():
    gid = np.repeat(np.arange(30), 10)
    s = GroupBatchSampler(gid, 6, seed=0)
    e0 = [b.tolist() for b in s.batches()]
    s.set_epoch(1)
    assert [b.tolist() for b in s.batches()] != e0
    s.set_epoch(0)
    assert [b.tolist() for b in s.batches()] == e0


def _groups_with_end_poses(n_groups=60, size=10, seed=0):
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-10, 10, size=(n_groups, 2))
    gid = np.repeat(np.arange(n_groups), size)
    xy = centre[gid] + rng.normal(0, 0.05, size=(len(gid), 2))
    th = rng.uniform(-np.pi, np.pi, size=n_groups)[gid]
    poses = np.column_stack([xy, np.sin(th), np.cos(th)])
    return gid, poses


def _mean_spread(gid, poses, batches):
    """Mean pairwise distance between the group end poses of a batch, over batches."""
    out = []
    for b in batches:
        groups = np.unique(gid[b])
        p = np.stack([poses[gid == g].mean(0) for g in groups])
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        out.append(d[np.triu_indices(len(groups), 1)].mean())
    return float(np.mean(out))


@pytest.mark.parametrize("world", [1, 2])
def test_hard_negative_batches_hold_near_end_poses_and_whole_groups(world):
    gid, poses = _groups_with_end_poses()
    kw = dict(seed=2, world_size=world, end_poses=poses)
    for rank in range(world):
        rand = list(GroupBatchSampler(gid, 6, rank=rank, **kw).batches())
        hard = list(GroupBatchSampler(gid, 6, rank=rank, hard_negative_ratio=1.0, **kw).batches())
        assert len(hard) == len(rand)
        for b in hard:
            assert (np.unique(gid[b], return_counts=True)[1] == 10).all()
        assert _mean_spread(gid, poses, hard) < 0.6 * _mean_spread(gid, poses, rand)
    # every group once an epoch, hard or not, and ranks disjoint
    seen = []
    for rank in range(world):
        s = GroupBatchSampler(gid, 6, rank=rank, hard_negative_ratio=0.5, **kw)
        seen += [g for b in s.batches() for g in np.unique(gid[b])]
    assert len(seen) == len(set(seen)) == 60 // (6 * world) * 6 * world


def test_hard_negative_share_and_options():
    gid, poses = _groups_with_end_poses(120)
    s = GroupBatchSampler(gid, 6, seed=0, end_poses=poses, hard_negative_ratio=0.25, lengths=np.ones(len(gid)),
                          length_buckets=4)
    batches = list(s.batches())
    assert len(batches) == 20
    # a hard batch is its anchor's 5 nearest unused groups: its spread is far below a random one's
    spreads = np.array([_mean_spread(gid, poses, [b]) for b in batches])
    assert 3 <= (spreads < 4.0).sum() <= 8
    with pytest.raises(ValueError):
        GroupBatchSampler(gid, 6, hard_negative_ratio=0.5)
    with pytest.raises(ValueError):
        GroupBatchSampler(gid, 6, end_poses=poses, hard_negative_ratio=1.5)
