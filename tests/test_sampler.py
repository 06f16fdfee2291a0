import numpy as np
import pytest

from bitnav.training.sampler import GroupBatchSampler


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
