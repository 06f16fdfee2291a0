"""The fast paths of docs/speed.md against their references: GRUScan against nn.GRU autograd,
the numba streaming kernels against the NumPy ones and batch encoding. Never timed here."""

import logging
import subprocess
import sys

import numpy as np
import pytest
import torch

from bitnav.errors import InputError
from bitnav.memory import TrajectoryMemory, streaming
from bitnav.memory.kernels import GRUCell, GRUStack, Head
from bitnav.models import EncoderConfig, TrajectoryEncoder
from bitnav.models.backbones import GRUScan, numba

needs_numba = pytest.mark.skipif(numba is None, reason="numba not installed")


def _padded_batch(seed, B=6, T=17, F=7, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    lengths[0] = T - 3  # trailing all-padding steps as well
    x = torch.randn(B, T, F, generator=g, dtype=dtype)
    x[torch.arange(T)[None] >= lengths[:, None]] = 1e3  # garbage in the padding must not matter
    return x, lengths


def _grads(model, impl, x, lengths, w):
    """Backbone outputs on valid steps, and the gradients of sum(w * outputs) w.r.t. x and weights."""
    model.backbone.impl = impl
    model.zero_grad()
    x = x.clone().requires_grad_()
    h = model.backbone(x, lengths)  # (B, T, C)
    mask = (torch.arange(x.shape[1])[None] < lengths[:, None])[..., None]
    (h * w * mask).sum().backward()
    return h * mask, x.grad, {k: p.grad.clone() for k, p in model.backbone.named_parameters()}


@pytest.mark.parametrize("fused", [True, False] if numba is not None else [False])
@pytest.mark.parametrize("arch,num_layers", [("bigru", 2), ("bigru", 1), ("gru", 2), ("gru", 3)])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_gru_scan_matches_nn_gru_autograd(arch, num_layers, dtype, tol, fused, monkeypatch):
    monkeypatch.setattr(GRUScan, "fused", fused)
    torch.manual_seed(0)
    m = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=24, num_layers=num_layers, head_hidden=8,
                                        embed_dim=8)).to(dtype)
    x, lengths = _padded_batch(1, dtype=dtype)
    w = torch.randn(x.shape[0], x.shape[1], m.config.step_dim, dtype=dtype)
    ref, got = _grads(m, "nn", x, lengths, w), _grads(m, "scan", x, lengths, w)
    assert (ref[0] - got[0]).abs().max() < tol
    assert (ref[1] - got[1]).abs().max() < tol * 10
    for k in ref[2]:
        assert (ref[2][k] - got[2][k]).abs().max() < tol * 10, k


@pytest.mark.parametrize("arch", ["bigru", "gru"])
def test_gru_scan_is_padding_invariant(arch):
    """A row in a padded batch gives the outputs and input gradients it gives alone."""
    torch.manual_seed(2)
    m = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=16, head_hidden=8, embed_dim=8))
    x, lengths = _padded_batch(3)
    w = torch.randn(x.shape[0], x.shape[1], m.config.step_dim)
    h, gx, _ = _grads(m, "scan", x, lengths, w)
    assert (h[torch.arange(x.shape[1])[None] >= lengths[:, None]] == 0).all()  # padding is zero, as when packed
    for b in range(len(lengths)):
        n = int(lengths[b])
        h1, gx1, _ = _grads(m, "scan", x[b:b + 1, :n], lengths[b:b + 1], w[b:b + 1, :n])
        assert (h1[0] - h[b, :n]).abs().max() < 1e-5
        assert (gx1[0] - gx[b, :n]).abs().max() < 1e-5
        assert (gx[b, n:] == 0).all()


def test_gru_scan_keeps_state_dict_and_trains_under_bf16_autocast():
    torch.manual_seed(0)
    m = TrajectoryEncoder(EncoderConfig(hidden_size=16, head_hidden=8, embed_dim=8))
    keys = list(m.state_dict())
    assert keys == list(TrajectoryEncoder(EncoderConfig(hidden_size=16, head_hidden=8, embed_dim=8)).state_dict())
    assert "backbone.layers.0.fwd.weight_hh_l0" in keys and m.backbone.impl == "scan"
    x, lengths = _padded_batch(4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        z = m(x, lengths).z
    z.float().sum().backward()
    g = m.backbone.layers[0]["fwd"].weight_ih_l0.grad
    assert g is not None and g.dtype == torch.float32 and torch.isfinite(g).all()
    m.backbone.impl = "nn"
    with torch.no_grad():
        ref = m(x, lengths).z
    assert (ref - z.float()).abs().max() < 0.05  # bf16 rounding of the GEMM operands only
    with pytest.raises(ValueError, match="implementation"):
        m.backbone.impl = "fast"
        m(x, lengths)


@needs_numba
@pytest.mark.parametrize("H", [24, 30])  # 3H a multiple of 4 and not
def test_numba_cell_equals_numpy_cell(H):
    torch.manual_seed(0)
    gru = torch.nn.GRU(7, H, num_layers=2, batch_first=True)
    x = torch.randn(1, 200, 7)
    with torch.no_grad():
        ref = gru(x)[0][0].numpy()
    first = GRUCell(gru, 0, "numpy")
    inputs = [x[0].numpy(), first.run(first.input_gates(x[0].numpy()))]  # each layer's input (T, in)
    for layer, inp in enumerate(inputs):
        fast, slow = GRUCell(gru, layer, "numba"), GRUCell(gru, layer, "numpy")
        gi = slow.input_gates(inp)
        for reverse in (False, True):
            a, b = fast.run(gi, reverse=reverse), slow.run(gi, reverse=reverse)
            assert np.abs(a - b).max() < 1e-5
        h_f = h_s = np.zeros(H, np.float32)
        for s in range(len(inp)):
            h_f, h_s = fast.layer_step(inp[s], h_f), slow.layer_step(inp[s], h_s)
        assert np.abs(h_f - h_s).max() < 1e-5
    assert np.abs(h_f - ref[-1]).max() < 1e-5


@needs_numba
@pytest.mark.parametrize("I,H,weights", [(7, 24, "float32"), (7, 40, "float32"), (7, 40, "float16"),
                                          (48, 16, "float32")])
def test_gru_stack_equals_nn_gru_and_the_numpy_cells(I, H, weights):
    """The fused all-layer step (a narrow first input, read transposed, and a wide second
    one when H >= 32; a wide first input exactly 3H wide) against the NumPy cells on the
    same weights, and against nn.GRU."""
    torch.manual_seed(3)
    gru = torch.nn.GRU(I, H, num_layers=2, batch_first=True)
    x = torch.randn(1, 120, I)
    fast, slow = GRUStack(gru, "numba", weights), GRUStack(gru, "numpy", weights)
    ref_total = np.zeros(H)
    with torch.no_grad():
        if weights == "float16":  # the reference model has the rounded weights too
            for name, p in gru.named_parameters():
                if name.startswith("weight"):
                    p.copy_(p.half().float())
        ref = gru(x)[0][0].numpy()
    for s in range(x.shape[1]):
        fast.step(x[0, s].numpy())
        slow.step(x[0, s].numpy())
        ref_total += ref[s]
    for a, b in ((fast.h, slow.h), (fast.last, slow.last), (fast.total, slow.total)):
        assert np.abs(a - b).max() < 1e-5
    assert np.abs(fast.last - ref[-1]).max() < 1e-5
    assert np.abs(fast.total - ref_total).max() < 1e-4
    assert np.abs(fast.pooled(120, True) - np.concatenate([ref_total / 120, ref[-1]])).max() < 1e-5
    fast.reset()
    assert not fast.h.any() and not fast.total.any()


@needs_numba
@pytest.mark.parametrize("weights", ["float32", "float16"])
@pytest.mark.parametrize("heading_dims", [0, 4])
def test_head_kernel_equals_the_encoder_head(weights, heading_dims):
    torch.manual_seed(4)
    cfg = EncoderConfig(arch="gru", hidden_size=32, head_hidden=48, embed_dim=16, heading_dims=heading_dims,
                        heading_scale=0.3)
    enc = TrajectoryEncoder(cfg).eval()
    pooled = torch.randn(5, 32)
    with torch.no_grad():
        if weights == "float16":
            for m in (enc.head.fc1, enc.head.fc2, enc.head.fc3, enc.head.fc4):
                if m is not None:
                    m.weight.copy_(m.weight.half().float())
        ref = enc.head_outputs(pooled)
    for backend in ("numba", "numpy"):
        head = Head(enc.head, backend, weights, cfg.z_scales)
        for i in range(5):
            z, u, hidden = head(pooled[i].numpy())
            assert z.shape == (16 + heading_dims,) and z.dtype == np.float32
            assert np.abs(z - ref.z[i].numpy()).max() < 1e-6
            assert np.abs(u - ref.u[i].numpy()).max() < 1e-5
            assert np.abs(hidden - ref.hidden[i].numpy()).max() < 1e-5


@pytest.mark.parametrize("arch,mode", [("bigru", "exact"), ("gru", "incremental")])
def test_float16_memory_is_the_float32_memory_to_half_precision(arch, mode):
    """weights="float16": each backend equals the other (the same rounded weights), and z
    stays within 3e-3 of the float32 memory over 400 steps (no drift with t)."""
    torch.manual_seed(5)
    enc = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=64, head_hidden=32, embed_dim=16)).eval()
    backends = ["numpy", "numba"] if numba else ["numpy"]
    half = {be: TrajectoryMemory(enc, mode, backend=be, weights="float16") for be in backends}
    full = TrajectoryMemory(enc, mode, backend="numpy")
    worst = 0.0
    for t, a in enumerate(np.random.default_rng(6).integers(0, 4, size=400), 1):
        full.step(int(a))
        for mem in half.values():
            mem.step(int(a))
        if t % 50 == 0:
            zs = [mem.embedding().numpy() for mem in half.values()]
            assert np.abs(zs[0] - zs[-1]).max() < 1e-5
            worst = max(worst, float(np.abs(zs[0] - full.embedding().numpy()).max()))
    assert 0 < worst < 3e-3  # rounded, so not identical, but close


def test_memory_refuses_an_unknown_weight_precision_and_float16_without_kernels():
    enc = TrajectoryEncoder(EncoderConfig(arch="lstm", hidden_size=8, head_hidden=8, embed_dim=4)).eval()
    with pytest.raises(InputError, match="float32 or float16"):
        TrajectoryMemory(enc, weights="int8")
    with pytest.raises(InputError, match="needs the GRU kernels"):
        TrajectoryMemory(enc, weights="float16")


@pytest.mark.parametrize("arch,mode", [("bigru", "exact"), ("gru", "incremental")])
def test_memory_backends_agree_with_each_other_and_batch_encoding(arch, mode):
    torch.manual_seed(1)
    enc = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=32, head_hidden=16, embed_dim=8)).eval()
    mems = {be: TrajectoryMemory(enc, mode, backend=be) for be in (["numpy", "numba"] if numba else ["numpy"])}
    acts = np.random.default_rng(2).integers(0, 4, size=150)
    for t, a in enumerate(acts, 1):
        outs = {}
        for be, mem in mems.items():
            mem.step(int(a))
            if t % 37 == 0 or t == 1:
                outs[be] = mem.embedding("pooled").numpy()
        if outs:
            ref = enc.embed_actions([acts[:t]], output="pooled")[0]
            for be, o in outs.items():
                assert np.abs(o - ref).max() < 1e-5, be


@pytest.mark.parametrize("arch,pooling", [("bigru", "mean"), ("transformer", "mean"), ("bigru", "mean_ends")])
def test_windowed_exact_memory_equals_batch_encoding_of_the_last_rows(arch, pooling):
    torch.manual_seed(3)
    enc = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=24, head_hidden=16, embed_dim=8, d_model=16,
                                          pooling=pooling)).eval()
    N = 20
    mem = TrajectoryMemory(enc, "exact", window=N)
    acts = np.random.default_rng(5).integers(0, 4, size=90)
    x, _ = enc.featurize([acts])  # (1, T, F): features of the whole path, measured from its start
    for t, a in enumerate(acts, 1):
        mem.step(int(a))
        if t in (1, N - 1, N, N + 1, 41, 90):  # 41: just past the first trim of the buffers
            lo = max(0, t - N)
            with torch.no_grad():
                ref = enc(x[:, lo:t], torch.tensor([t - lo])).pooled[0]
            assert (mem.embedding("pooled") - ref).abs().max() < 1e-5, t
    assert all(rows.n < 2 * N + 1 for rows in mem._per_step)  # memory stays O(window)
    with pytest.raises(Exception, match="window"):
        TrajectoryMemory(TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=8)), "incremental", window=5)


def test_long_exact_memory_states_its_cost_once(monkeypatch, caplog):
    monkeypatch.setattr(streaming, "LONG_EXACT", 5)
    enc = TrajectoryEncoder(EncoderConfig(hidden_size=8, head_hidden=8, embed_dim=8)).eval()
    mem = TrajectoryMemory(enc, "exact")
    with caplog.at_level(logging.WARNING, logger="bitnav.memory.streaming"):
        for a in range(12):
            mem.step(a % 4)
            mem.embedding()
    assert sum("window=N" in r.message for r in caplog.records) == 1


def test_without_numba_everything_falls_back_to_numpy():
    code = """
import sys; sys.modules['numba'] = None
import numpy as np, torch
from bitnav.memory import TrajectoryMemory
from bitnav.memory.kernels import DEFAULT_BACKEND
from bitnav.models import EncoderConfig, TrajectoryEncoder
from bitnav.models.backbones import GRUScan
assert DEFAULT_BACKEND == 'numpy' and not GRUScan.fused
enc = TrajectoryEncoder(EncoderConfig(hidden_size=8, head_hidden=8, embed_dim=8))
mem = TrajectoryMemory(enc.eval())
acts = [1, 2, 3, 1, 1]
mem.extend(acts)
assert np.abs(mem.embedding().numpy() - enc.embed_actions([acts])[0]).max() < 1e-5
x, lengths = enc.featurize([acts, acts[:3]])
enc.train()(x, lengths).z.sum().backward()
print('ok')
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
