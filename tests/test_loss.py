import math

import pytest
import torch
from pytorch_metric_learning.losses import SupConLoss

from bitnav.losses import multi_positive_infonce


def loop_reference(z, y, tau):
    """Eq. (14)-(15) with explicit loops; anchors without positives are skipped."""
    B = len(y)
    total, n = 0.0, 0
    for i in range(B):
        pos = [j for j in range(B) if j != i and y[j] == y[i]]
        if not pos:
            continue
        denom = sum(math.exp(float(z[i] @ z[k]) / tau) for k in range(B) if k != i)
        total += -sum(math.log(math.exp(float(z[i] @ z[j]) / tau) / denom) for j in pos) / len(pos)
        n += 1
    return total / n


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("labels", [
    [0] * 10 + [1] * 10 + [2] * 10,  # the paper's shape, smaller
    [0] * 10 + [1] * 10 + [2],  # one group with a single member
    [0, 0, 1, 1, 1, 2, 3, 3, 3, 3],
])
def test_matches_loop_and_supcon(dtype, labels):
    torch.manual_seed(0)
    y = torch.tensor(labels)
    z = torch.nn.functional.normalize(torch.randn(len(y), 16, dtype=dtype), dim=1)
    out = multi_positive_infonce(z, y, 0.07)
    assert abs(float(out["loss"]) - loop_reference(z.double(), y.tolist(), 0.07)) < 1e-5
    assert abs(float(out["loss"]) - float(SupConLoss(temperature=0.07)(z, y))) < 1e-5
    singles = (torch.bincount(y)[y] == 1)
    assert int(out["n_anchors"]) == len(y) - int(singles.sum())
    assert torch.isnan(out["per_anchor"][singles]).all()


def test_stable_for_confident_embeddings_and_low_temperature():
    y = torch.tensor([0] * 10 + [1] * 10)
    z = torch.nn.functional.one_hot(y, 4).float()
    out = multi_positive_infonce(z, y, tau=0.001)  # exp(1000) would overflow without logsumexp
    assert torch.isfinite(out["loss"])
    # perfect clustering: each positive gets probability 1/9
    assert abs(float(out["loss"]) - math.log(9)) < 1e-4


def test_gradients_flow_and_no_positive_raises():
    z = torch.nn.functional.normalize(torch.randn(6, 4), dim=1).requires_grad_()
    multi_positive_infonce(z, torch.tensor([0, 0, 0, 1, 1, 1]))["loss"].backward()
    assert z.grad is not None and torch.isfinite(z.grad).all()
    with pytest.raises(ValueError, match="single member"):
        multi_positive_infonce(z.detach(), torch.arange(6))
