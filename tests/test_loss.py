import math

import pytest
import torch
from pytorch_metric_learning.losses import SupConLoss

from bitnav.losses import multi_positive_infonce
from bitnav.losses.distill import similarity_distillation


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


def distill_loop_reference(s, t, tau):
    """KL(p_i || q_i) over j != i, averaged over anchors, with explicit loops."""
    B = len(s)
    total = 0.0
    for i in range(B):
        others = [j for j in range(B) if j != i]
        zp = sum(math.exp(float(t[i] @ t[k]) / tau) for k in others)
        zq = sum(math.exp(float(s[i] @ s[k]) / tau) for k in others)
        for j in others:
            p = math.exp(float(t[i] @ t[j]) / tau) / zp
            q = math.exp(float(s[i] @ s[j]) / tau) / zq
            total += p * math.log(p / q)
    return total / B


def test_similarity_distillation_matches_a_loop_and_is_zero_on_the_teacher():
    g = torch.Generator().manual_seed(0)
    s = torch.nn.functional.normalize(torch.randn(12, 8, generator=g, dtype=torch.float64), dim=1)
    t = torch.nn.functional.normalize(torch.randn(12, 5, generator=g, dtype=torch.float64), dim=1)  # other width
    for tau in (0.03, 0.1):
        assert float(similarity_distillation(s, t, tau)) == pytest.approx(distill_loop_reference(s, t, tau), rel=1e-9)
    assert float(similarity_distillation(t, t, 0.05)) == pytest.approx(0.0, abs=1e-12)
    # a rotated copy has the teacher's similarities, so nothing to learn; gradients reach the student only
    q, _ = torch.linalg.qr(torch.randn(5, 5, generator=g, dtype=torch.float64))
    assert float(similarity_distillation(t @ q, t, 0.05)) == pytest.approx(0.0, abs=1e-10)
    s.requires_grad_(True)
    tt = t.clone().requires_grad_(True)
    similarity_distillation(s, tt, 0.05).backward()
    assert s.grad.abs().sum() > 0 and tt.grad is None
    with pytest.raises(ValueError):
        similarity_distillation(s[:1], t[:1], 0.05)
