"""Training the memory for a robot (issue 56): both channels as input, noisy executions in
the batches.

- ``7d_cmd`` reads the measured motion and the commands' own dead reckoning; on the lattice
  its halves agree, from poses its first half is the poses' 7-D features and its second the
  lattice's. The streaming memory equals the batch encoding on lattice steps and on pose
  steps with their commands; a pose step without its command is refused and changes nothing.
- A ``7d_cmd`` run starts from a ``7d`` encoder at the same z, for every architecture.
- A noisy batch replaces (or adds) a share of its rows by executions of their commands,
  reproducible from its seed; the rows it leaves are the lattice's.
- A run with noisy executions resumes to the same weights; bad noise options are one line.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bitnav.cli.main import main
from bitnav.data.feature_table import FeatureTable
from bitnav.data.procedural import random_trajectories
from bitnav.data.robot import NoisyExecutions, execute
from bitnav.errors import InputError
from bitnav.evaluation.robustness import embed_features
from bitnav.features.motion import motion_features, motion_features_from_poses
from bitnav.memory import TrajectoryMemory
from bitnav.models import EncoderConfig, TrajectoryEncoder
from bitnav.training.config import TrainConfig
from bitnav.training.loop import init_weights, train

TINY = {"hidden_size": 16, "head_hidden": 16, "embed_dim": 8, "d_model": 16}


def test_both_channels_agree_on_the_lattice_and_part_under_noise():
    for a in random_trajectories(6, seed=4):
        lattice = motion_features(a, "7d_cmd")
        assert lattice.shape[1] == 12 and np.array_equal(lattice[:, :5], lattice[:, 7:])
        run = execute(a, "harsh", seed=1)
        both = motion_features_from_poses(run.measured_poses, a, "7d_cmd")
        np.testing.assert_array_equal(both[:, :7], motion_features_from_poses(run.measured_poses, a, "7d"))
        np.testing.assert_allclose(both[:, 7:], lattice[:, 7:], atol=1e-6)
        assert np.abs(both[:, :2] - lattice[:, :2]).max() > 0.01
    with pytest.raises(InputError, match="pass the actions"):
        motion_features_from_poses(run.measured_poses, None, "7d_cmd")


@pytest.mark.parametrize("arch,mode", [("gru", "incremental"), ("lstm", "incremental"), ("transformer", "exact"),
                                       ("bigru", "exact")])
def test_streaming_both_channels_equals_batch(arch, mode):
    torch.manual_seed(0)
    enc = TrajectoryEncoder(EncoderConfig(arch=arch, feature_set="7d_cmd", **TINY)).eval()
    a = random_trajectories(1, seed=8)[0]
    mem = TrajectoryMemory(enc, mode)
    for t, x in enumerate(a, 1):
        mem.step(int(x))
        if t % 7 == 0 or t == len(a):
            assert np.abs(mem.embedding().numpy() - enc.embed_actions([a[:t]])[0]).max() < 1e-5
    run = execute(a, "locobot", seed=2)
    mem.reset(start_pose=run.measured_poses[0])
    for t, (x, p) in enumerate(zip(a, run.measured_poses[1:]), 1):
        mem.step(int(x), pose=p)
        if t % 7 == 0 or t == len(a):
            ref = embed_features(enc, [motion_features_from_poses(run.measured_poses[:t + 1], a[:t], "7d_cmd")])[0]
            assert np.abs(mem.embedding().numpy() - ref).max() < 1e-5
    before = mem.embedding().numpy().copy()
    with pytest.raises(InputError, match="reads the command as well"):
        mem.step(pose=run.measured_poses[-1])
    assert mem.t == len(a) and np.array_equal(mem.embedding().numpy(), before)


@pytest.mark.parametrize("arch", ["gru", "lstm", "transformer", "bigru"])
def test_both_channels_start_from_a_7d_encoder_at_its_z(arch):
    torch.manual_seed(0)
    start = TrajectoryEncoder(EncoderConfig(arch=arch, **TINY)).eval()
    model = TrajectoryEncoder(EncoderConfig(arch=arch, feature_set="7d_cmd", **TINY)).eval()
    init_weights(model, start, "start")
    trajs = random_trajectories(4, seed=5)
    np.testing.assert_allclose(model.embed_actions(trajs), start.embed_actions(trajs), atol=1e-6)
    runs = [execute(a, "harsh", seed=i) for i, a in enumerate(trajs)]
    measured = lambda fs: [motion_features_from_poses(r.measured_poses, r.commands, fs) for r in runs]  # noqa: E731
    np.testing.assert_allclose(embed_features(model, measured("7d_cmd")), embed_features(start, measured("7d")),
                               atol=1e-6)  # z reads the measured half alone at the start
    with pytest.raises(InputError, match="differs from the run's"):
        init_weights(TrajectoryEncoder(EncoderConfig(arch=arch, feature_set="5d", **TINY)), start, "start")


@pytest.fixture(scope="module")
def groups(tmp_path_factory):
    d = tmp_path_factory.mktemp("g")
    main(["data", "build", "--procedural", "24", "--variants", "4", "--out", str(d / "train.parquet"), "--seed", "1"])
    return d


def test_noisy_batches_replace_or_add_a_share_reproducibly(groups):
    ft = FeatureTable.from_file(groups / "train.parquet", "7d")
    idx = np.arange(40)
    noise = NoisyExecutions(("act_10pct_3deg",), (1.0, 1.0))
    x0, l0, g0 = ft.batch(idx)
    x1, l1, g1 = ft.batch(idx, noise, 0.5, seed=(3, 1))
    x2, _, _ = ft.batch(idx, noise, 0.5, seed=(3, 1))
    assert torch.equal(x1, x2) and torch.equal(l1, l0) and torch.equal(g1, g0)
    changed = [(x1[j, :l0[j]] - x0[j, :l0[j]]).abs().max() > 1e-4 for j in range(len(idx))]
    assert 8 <= sum(changed) <= 32  # about half
    for j in np.flatnonzero(~np.array(changed)):  # the rows left are the lattice's
        assert torch.equal(x1[j], x0[j])
    xa, la, ga = ft.batch(idx, noise, 0.5, add=True, seed=(3, 1))
    n = len(xa) - len(idx)
    assert 8 <= n <= 32 and torch.equal(xa[:len(idx), :x0.shape[1]], x0) and torch.equal(ga[:len(idx)], g0)
    assert set(ga[len(idx):].tolist()) <= set(g0.tolist())
    assert torch.equal(ft.batch(idx, noise, 0.0, seed=1)[0], x0)


def test_a_noisy_run_resumes_to_the_same_weights_and_bad_options_are_one_line(groups, tmp_path):
    from safetensors.torch import load_file

    kw = dict(data=str(groups / "train.parquet"), epochs=2, groups_per_batch=4, warmup_steps=2,
              checkpoint_every=3, progress=False, encoder={**TINY, "feature_set": "7d_cmd"},
              motion_noise=["locobot", "harsh"], motion_noise_levels=[0.5, 1.5])
    full = train(TrainConfig(out=str(tmp_path / "a"), **kw))
    assert train(TrainConfig(out=str(tmp_path / "b"), **kw), interrupt_after=5)["interrupted"]
    resumed = train(TrainConfig(out=str(tmp_path / "b"), **kw), resume=True)
    assert resumed["global_step"] == full["global_step"]
    a, b = (load_file(str(tmp_path / r / "checkpoints" / f"step-{full['global_step']:07d}" / "model.safetensors"))
            for r in ("a", "b"))
    assert max(float((a[k] - b[k]).abs().max()) for k in a) == 0.0
    for bad, msg in [(dict(motion_noise=["segway"]), "unknown motion model"),
                     (dict(motion_noise=["harsh"], motion_noise_levels=[2, 1]), "noise levels"),
                     (dict(motion_noise=["harsh"], motion_noise_levels=[1]), "motion_noise_levels"),
                     (dict(motion_noise="harsh"), "motion_noise"),
                     (dict(motion_noise=["harsh"], motion_noise_share=1.5), "motion_noise_share")]:
        with pytest.raises(InputError, match=msg):
            TrainConfig(data="x", **bad)
