"""Routes and their dynamic time warping (features/route.py), the route teacher's loss, and
training with it."""

import functools
import json
import math

import numpy as np
import pytest
import torch
from test_training import TINY, _cfg, groups  # noqa: F401  (the fixture)

from bitnav.errors import InputError
from bitnav.features.motion import motion_features
from bitnav.features.route import dtw_matrix, routes, routes_from_positions
from bitnav.losses.distill import route_distillation
from bitnav.training.loop import train


def dtw_reference(a, b):
    """The textbook recursion, memoised: cost of the best monotone alignment over n + m."""
    @functools.lru_cache(maxsize=None)
    def D(i, j):
        if i == 0 and j == 0:
            return 0.0
        if i == 0 or j == 0:
            return math.inf
        return math.dist(a[i - 1], b[j - 1]) + min(D(i - 1, j), D(i, j - 1), D(i - 1, j - 1))
    return D(len(a), len(b)) / (len(a) + len(b))


def test_dtw_matches_the_recursion_and_is_symmetric_among_queries():
    rng = np.random.default_rng(0)
    acts = [rng.choice([1, 1, 1, 2, 3], size=n).tolist() + [0] for n in (3, 9, 14, 1, 20)]
    packed = routes(acts)
    pts, off = packed
    lists = [tuple(map(tuple, pts[off[i]:off[i + 1]])) for i in range(len(acts))]
    full = dtw_matrix(packed, packed)
    for i in range(len(acts)):
        for j in range(len(acts)):
            assert full[i, j] == pytest.approx(dtw_reference(lists[i], lists[j]), abs=1e-12)
    np.testing.assert_allclose(dtw_matrix(packed), full, atol=1e-12)
    assert np.all(np.diag(full) == 0)


def test_a_route_is_the_start_and_the_positions_after_every_move():
    acts = [1, 2, 1, 3, 3, 1, 0]  # forward, left, forward, right, right, forward, stop
    pts, off = routes([acts])
    c = motion_features(acts, "7d")[:, :2]
    moved = [0, 2, 5]  # the steps that move
    np.testing.assert_allclose(pts, np.vstack([[0.0, 0.0], c[moved]]), atol=1e-12)
    assert off.tolist() == [0, 4]
    padded = np.zeros((2, 9, 2))
    padded[0, :7] = c
    padded[1, :3] = c[:3]
    pts2, off2 = routes_from_positions(padded, [7, 3])
    assert off2.tolist() == [0, 4, 7] and np.allclose(pts2[:4], pts)


def test_route_distillation_matches_a_loop():
    rng = np.random.default_rng(1)
    s = torch.nn.functional.normalize(torch.randn(6, 4, dtype=torch.float64), dim=1)
    d = torch.as_tensor(rng.random((6, 6)))
    d = (d + d.T) / 2
    tau, sigma = 0.1, 0.3
    total = 0.0
    for i in range(6):
        others = [j for j in range(6) if j != i]
        zp = sum(math.exp(-float(d[i, k]) / sigma) for k in others)
        zq = sum(math.exp(float(s[i] @ s[k]) / tau) for k in others)
        for j in others:
            p = math.exp(-float(d[i, j]) / sigma) / zp
            q = math.exp(float(s[i] @ s[j]) / tau) / zq
            total += p * math.log(p / q)
    assert float(route_distillation(s, d, tau, sigma)) == pytest.approx(total / 6, rel=1e-9)


def test_the_training_step_adds_the_route_teacher_read_from_the_features(groups):  # noqa: F811
    """train_step's loss with route_weight is InfoNCE plus the weight times the KL to the DTW
    of the routes, the routes taken here from the actions (the step reads them from the 7-D
    features' positions)."""
    from bitnav.data.feature_table import FeatureTable
    from bitnav.losses.infonce import multi_positive_infonce
    from bitnav.models import EncoderConfig, TrajectoryEncoder
    from bitnav.training.loop import train_step

    torch.manual_seed(0)
    model = TrajectoryEncoder(EncoderConfig(**{**TINY, "arch": "gru"}))
    ft = FeatureTable.from_file(str(groups / "train.parquet"), "7d", model.kinematics)
    idx = np.flatnonzero(ft.group_id < 4)
    x, lengths, y = ft.batch(idx)
    tau, w, sigma = 0.07, 3.0, 0.2
    with torch.no_grad():
        z = model(x, lengths).z.float()
        d = torch.from_numpy(dtw_matrix(routes([ft.table.actions[i] for i in idx], model.kinematics)))
        want = float(multi_positive_infonce(z, y, tau)["loss"] + w * route_distillation(z, d, tau, sigma))
    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    out = train_step(model, opt, [(x, lengths, y)], tau, route_weight=w, route_sigma=sigma)
    assert out["loss"] == pytest.approx(want, rel=1e-5)
    assert out["route_kl"] == pytest.approx(float(route_distillation(z, d, tau, sigma)), rel=1e-5)
    assert "route_kl" not in train_step(model, opt, [(x, lengths, y)], tau)


def test_training_with_the_route_teacher_logs_and_stores_it(groups, tmp_path):  # noqa: F811
    """A run with route_weight logs the route KL, keeps the options in its checkpoint, and a
    feature set without positions or a zero sigma is refused by name."""
    train(_cfg(groups, tmp_path / "a", route_weight=2.0, route_sigma=0.2, encoder={**TINY, "arch": "gru"}))
    rows = [json.loads(r) for r in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["route_kl"]) for r in rows if r["split"] == "train")
    stored = json.loads((tmp_path / "a" / "best" / "config.json").read_text())["train"]
    assert stored["route_weight"] == 2.0 and stored["route_sigma"] == 0.2
    with pytest.raises(InputError, match="route_weight needs the 7d"):
        _cfg(groups, tmp_path / "c", route_weight=1.0, encoder={**TINY, "feature_set": "3d"})
    with pytest.raises(InputError, match="route_sigma"):
        _cfg(groups, tmp_path / "d", route_sigma=0.0)
