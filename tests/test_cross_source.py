"""Cross-source retrieval (follower executions against the official actions) and the resolution figure."""

import gzip
import json
import subprocess
import sys

import numpy as np
import pytest

from bitnav.errors import InputError
from bitnav.evaluation.cross_source import cross_source_benchmark, rank_metrics, real_executions
from bitnav.evaluation.resolution import resolution
from bitnav.features.motion import end_pose, resampled_path
from bitnav.models import EncoderConfig, TrajectoryEncoder


def _naive_ranks(q, g, target, metric):
    ranks = []
    for i in range(len(q)):
        if metric == "cosine":
            s = [float(np.dot(q[i], x) / np.linalg.norm(q[i]) / np.linalg.norm(x)) for x in g]
        else:
            s = [-float(np.linalg.norm(q[i] - x)) for x in g]
        ranks.append(1 + sum(v > s[target[i]] for v in s))
    return np.array(ranks)


@pytest.mark.parametrize("metric", ["cosine", "euclidean"])
def test_rank_metrics_equal_a_naive_loop(metric):
    rng = np.random.default_rng(0)
    g = rng.normal(size=(40, 6))
    target = rng.integers(0, 40, size=25)
    q = g[target] + rng.normal(scale=0.8, size=(25, 6))
    q[0] = g[target[0]]  # an exact match
    got = rank_metrics(q, g, target, metric)
    ref = _naive_ranks(q, g, target, metric)
    assert got["ranks"] == ref.tolist() and got["ranks"][0] == 1
    assert abs(got["top1"] - np.mean(ref == 1)) < 1e-6 and abs(got["top5"] - np.mean(ref <= 5)) < 1e-6
    assert abs(got["map"] - np.mean(1 / ref)) < 1e-6 and abs(got["mean_rank"] - ref.mean()) < 1e-5
    with pytest.raises(InputError, match="gallery is empty"):
        rank_metrics(q, g[:0], target)


def test_resampled_path_lies_on_the_path():
    straight = [[1] * 8, [2] * 6 + [1] * 8]  # 2 m ahead; the same after turning left 90 degrees
    r = resampled_path(straight, points=5)
    np.testing.assert_allclose(r[0].reshape(5, 2), [[0, 0], [0.5, 0], [1, 0], [1.5, 0], [2, 0]], atol=1e-6)
    np.testing.assert_allclose(r[1].reshape(5, 2), [[0, 0], [0, 0.5], [0, 1], [0, 1.5], [0, 2]], atol=1e-6)
    assert not resampled_path([[2, 3]], points=3).any()  # turning in place: the start repeated


def test_cross_source_on_real_paths(vlnce_root):
    ex = real_executions(vlnce_root, "val_unseen", ["greedy", "threshold-20"], progress=False, max_paths=40)
    assert len(ex["gt"]) == len(ex["queries"]["greedy"]) == 40
    enc = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=16, head_hidden=16, embed_dim=8))
    res = cross_source_benchmark({"tiny": enc}, ex, outputs=("z",))
    row = res["policies"]["greedy"]
    # the official actions as queries rank themselves first: the benchmark's identity check
    assert rank_metrics(end_pose(ex["gt"]), end_pose(ex["gt"]), np.arange(40), "euclidean")["top1"] == 1.0
    assert row["end_pose"]["top1"] > 0.9  # geometry alone tells 40 real paths apart
    assert 0.0 <= row["tiny/z"]["top1"] <= 1.0 and row["execution"]["median_end_diff_m"] < 0.5
    assert res["policies"]["threshold-20"]["execution"]["identical_to_gt"] <= row["execution"]["identical_to_gt"]


class _EndPoseEncoder:
    """An 'encoder' whose embedding is the end pose: it separates everything that ends apart."""

    def embed_actions(self, trajs, output="z"):
        return end_pose(trajs) + np.array([0, 0, 0, 3.0], dtype=np.float32)  # keep cosine well defined


def test_resolution_of_an_end_pose_oracle(vlnce_root):
    ex = real_executions(vlnce_root, "val_unseen", ["greedy"], progress=False, max_paths=80)
    r = resolution(_EndPoseEncoder(), ex["gt"], ex["queries"]["greedy"])
    assert r["paths"] == 80 and sum(r["pairs"]) <= 80 * 79 // 2
    assert r["same_path_p50"] < r["same_path_p95"]
    meds = [m for m in r["median"] if m is not None]
    assert meds[-1] > meds[0]  # paths that end far apart embed far apart


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "bitnav", *args], capture_output=True, text=True)


def test_cross_source_bad_inputs(vlnce_root, tmp_path):
    enc = tmp_path / "enc"
    TrajectoryEncoder(EncoderConfig(hidden_size=8, head_hidden=8, embed_dim=8)).save_pretrained(enc)
    empty = tmp_path / "vlnce" / "val_unseen"
    empty.mkdir(parents=True)
    with gzip.open(empty / "val_unseen.json.gz", "wt") as f:
        json.dump({"episodes": []}, f)
    with gzip.open(empty / "val_unseen_gt.json.gz", "wt") as f:
        json.dump({}, f)
    cases = [
        (["--checkpoint", str(enc), "--vlnce", str(vlnce_root), "--policies", "zigzag"], "unknown follower policy"),
        (["--checkpoint", str(enc), "--vlnce", str(vlnce_root), "--policies", "threshold-x"], "unknown follower policy"),
        (["--checkpoint", str(enc), "--vlnce", str(vlnce_root), "--split", "train"], "no ground-truth actions"),
        (["--checkpoint", str(enc), "--vlnce", str(tmp_path / "vlnce")], "'episodes' list is empty"),  # no gallery
    ]
    for args, msg in cases:
        r = _cli("eval", "cross-source", *args)
        assert r.returncode == 2 and msg in r.stderr and r.stderr.count("\n") == 1, r.stderr
