import math

import numpy as np
import pytest
import torch

from bitnav.errors import InputError
from bitnav.features import motion_features_from_poses
from bitnav.memory import TrajectoryMemory
from bitnav.models import EncoderConfig, TrajectoryEncoder


@pytest.mark.parametrize("arch,mode,pooling", [("bigru", "exact", "mean"), ("gru", "incremental", "mean"),
                                               ("lstm", "incremental", "mean"), ("gru", "exact", "mean"),
                                               ("transformer", "exact", "mean"), ("gru", "incremental", "mean_last"),
                                               ("lstm", "incremental", "mean_last"), ("gru", "exact", "mean_last"),
                                               ("bigru", "exact", "mean_ends")])
def test_streaming_equals_batch_encoding_of_every_prefix(arch, mode, pooling):
    torch.manual_seed(0)
    enc = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=32, head_hidden=32, embed_dim=16, d_model=32,
                                          pooling=pooling)).eval()
    mem = TrajectoryMemory(enc, mode)
    acts = np.random.default_rng(1).integers(0, 4, size=60)
    for t, a in enumerate(acts, 1):
        mem.step(int(a))
        for out in ("z", "pooled"):
            ref = enc.embed_actions([acts[:t]], output=out)[0]
            assert np.abs(mem.embedding(out).numpy() - ref).max() < 1e-5
    mem.reset()
    assert mem.t == 0
    with pytest.raises(InputError, match="empty"):
        mem.embedding()


@pytest.mark.parametrize("arch,mode,pooling", [("gru", "incremental", "mean_last"), ("bigru", "exact", "mean"),
                                               ("lstm", "incremental", "mean"), ("bigru", "exact", "mean_ends")])
@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("slot_input", ["pooled", "heading"])
def test_streaming_equals_batch_encoding_with_a_heading_slot(arch, mode, pooling, backend, slot_input):
    torch.manual_seed(2)
    enc = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=32, head_hidden=32, embed_dim=16, pooling=pooling,
                                          heading_dims=4, heading_scale=0.1, slot_input=slot_input)).eval()
    mem = TrajectoryMemory(enc, mode, backend=backend)
    acts = np.random.default_rng(5).integers(0, 4, size=40)
    ref = enc.prefix_embeddings(list(acts)) if arch != "bigru" else None
    for t, a in enumerate(acts, 1):
        mem.step(int(a))
        z = mem.embedding().numpy()
        want = enc.embed_actions([acts[:t]])[0]
        assert z.shape == (20,) and np.abs(z - want).max() < 1e-5
        assert abs(float(np.linalg.norm(z[16:])) - 0.1) < 1e-6
        if ref is not None:
            assert np.abs(ref[t - 1] - want).max() < 1e-5


def test_pose_steps_equal_batch_features_from_poses():
    torch.manual_seed(0)
    enc = TrajectoryEncoder(EncoderConfig(hidden_size=16, head_hidden=16, embed_dim=8)).eval()
    rng = np.random.default_rng(0)
    poses = [(1.0, -2.0, 3.0)]
    for _ in range(30):  # noisy odometry with slip, wrapped headings
        x, y, th = poses[-1]
        th = math.atan2(math.sin(th + rng.normal(0, 0.2)), math.cos(th + rng.normal(0, 0.2)))
        poses.append((x + rng.normal(0.1, 0.05), y + rng.normal(0, 0.05), th))
    poses = np.array(poses)
    mem = TrajectoryMemory(enc)
    mem.reset(start_pose=poses[0])
    for p in poses[1:]:
        mem.step(pose=p)
    feats = motion_features_from_poses(poses)
    with torch.no_grad():
        ref = enc(torch.from_numpy(feats)[None], torch.tensor([len(feats)])).z[0]
    assert (mem.embedding() - ref).abs().max() < 1e-5


def test_mode_and_input_errors():
    enc = TrajectoryEncoder(EncoderConfig(hidden_size=8, head_hidden=8, embed_dim=8))
    with pytest.raises(InputError, match="causal encoder"):
        TrajectoryMemory(enc, "incremental")
    mem = TrajectoryMemory(enc)
    with pytest.raises(InputError, match="start_pose"):
        mem.step(pose=(0, 0, 0))
    with pytest.raises(InputError):
        mem.step("jump")


def test_numpy_gru_cell_matches_nn_gru_both_directions():
    from bitnav.memory.kernels import GRUCell

    torch.manual_seed(0)
    gru = torch.nn.GRU(24, 64, num_layers=2, batch_first=True)
    x = torch.randn(1, 300, 24)
    with torch.no_grad():
        ref, _ = gru(x)
    cells = [GRUCell(gru, 0), GRUCell(gru, 1)]
    h = x[0].numpy()
    for cell in cells:
        h = cell.run(cell.input_gates(h))
    assert np.abs(h - ref[0].numpy()).max() < 1e-5
    # reverse=True is the same recurrence over the flipped sequence, written back in time order
    one = torch.nn.GRU(24, 64, batch_first=True)
    with torch.no_grad():
        ref_b = one(x.flip(1))[0].flip(1)[0].numpy()
    cell = GRUCell(one)
    assert np.abs(cell.run(cell.input_gates(x[0].numpy()), reverse=True) - ref_b).max() < 1e-5


def test_exact_bigru_memory_stays_exact_on_long_trajectories():
    torch.manual_seed(3)
    enc = TrajectoryEncoder(EncoderConfig(hidden_size=48, head_hidden=32, embed_dim=16)).eval()
    mem = TrajectoryMemory(enc, "exact")
    acts = np.random.default_rng(4).integers(1, 4, size=400)
    for t, a in enumerate(acts, 1):
        mem.step(int(a))
        if t in (1, 257, 400):  # 257: past the first growth of the row buffers
            ref = enc.embed_actions([acts[:t]], output="pooled")[0]
            assert np.abs(mem.embedding("pooled").numpy() - ref).max() < 1e-5


@pytest.mark.parametrize("num_layers", [1, 3])
def test_exact_bigru_memory_with_other_depths(num_layers):
    torch.manual_seed(5)
    enc = TrajectoryEncoder(EncoderConfig(hidden_size=24, num_layers=num_layers, head_hidden=16, embed_dim=8)).eval()
    mem = TrajectoryMemory(enc, "exact")
    acts = np.random.default_rng(6).integers(1, 4, size=40)
    for t, a in enumerate(acts, 1):
        mem.step(int(a))
        if t % 13 == 0:
            assert np.abs(mem.embedding().numpy() - enc.embed_actions([acts[:t]])[0]).max() < 1e-5


@pytest.mark.parametrize("arch", ["gru", "lstm"])
def test_incremental_memory_keeps_constant_state(arch):
    """10,000 steps leave no per-step buffer behind: the feature rows stay empty and the
    memory's allocations do not grow between step 1,000 and step 10,000."""
    import tracemalloc

    torch.manual_seed(0)
    enc = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=8, head_hidden=8, embed_dim=8)).eval()
    mem = TrajectoryMemory(enc, "incremental")
    acts = np.random.default_rng(2).integers(0, 4, size=10_000)
    for a in acts[:1000]:
        mem.step(int(a))
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for a in acts[1000:]:
        mem.step(int(a))
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert mem.t == 10_000 and mem._rows.n == 0
    assert grown < 64_000  # a row list would hold 9,000 x 7 floats (250 kB) by now
    ref = enc.embed_actions([acts], output="pooled")[0]
    assert np.abs(mem.embedding("pooled").numpy() - ref).max() < 1e-4


@pytest.mark.parametrize("call", [
    lambda m: m.reset(start_pose=(math.nan, 0, 0)),
    lambda m: m.reset(start_pose=(1, 2)),
    lambda m: m.reset(start_pose="abc"),
    lambda m: (m.reset(start_pose=(0, 0, 0)), m.step(pose="abc")),
    lambda m: (m.reset(start_pose=(0, 0, 0)), m.step(pose=(0, 0, math.inf))),
    lambda m: (m.reset(start_pose=(0, 0, 0)), m.step(pose=[[0, 0, 0]])),
])
def test_bad_poses_are_input_errors(call):
    enc = TrajectoryEncoder(EncoderConfig(hidden_size=8, head_hidden=8, embed_dim=8))
    mem = TrajectoryMemory(enc)
    with pytest.raises(InputError, match="three finite numbers") as e:
        call(mem)
    assert "\n" not in str(e.value)


def test_the_exact_memory_states_its_growth_and_a_refused_pose_changes_nothing(monkeypatch, caplog):
    import logging

    import bitnav.memory.streaming as streaming

    torch.manual_seed(0)
    enc = TrajectoryEncoder(EncoderConfig(hidden_size=16, head_hidden=16, embed_dim=8))
    exact = TrajectoryMemory(enc)
    # float32: the 7-D feature row, layer 1's forward output, its input gates both ways and
    # layer 2's fixed half of its input gates both ways (3H each): 13,340 B a step at H = 256
    assert exact.bytes_per_step() == 4 * (7 + 16 + 4 * 48)
    assert TrajectoryMemory(enc, window=8).bytes_per_step() == 0
    gru = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=16, head_hidden=16, embed_dim=8))
    assert TrajectoryMemory(gru).bytes_per_step() == 0  # incremental: O(1) state
    monkeypatch.setattr(streaming, "LONG_EXACT", 5)
    with caplog.at_level(logging.WARNING, logger="bitnav.memory.streaming"):
        exact.extend([1] * 8)
    said = [r.getMessage() for r in caplog.records if "KiB a step" in r.getMessage()]
    assert len(said) == 1 and "window=N" in said[0]  # once, at the step past the limit
    mem = TrajectoryMemory(gru)
    mem.reset(start_pose=(0, 0, 0))
    mem.step(pose=(0.25, 0, 0))
    before = (mem.t, mem.embedding().clone())
    with pytest.raises(InputError, match="jumps"):
        mem.step(pose=(9.0, 0, 0))
    assert mem.t == before[0] and torch.equal(mem.embedding(), before[1])
