import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml
from conftest import free_port
from safetensors.torch import load_file

from bitnav.cli.main import main
from bitnav.errors import InputError
from bitnav.models import EncoderConfig, TrajectoryEncoder
from bitnav.training.config import TrainConfig
from bitnav.training.loop import init_weights, train

TINY = {"hidden_size": 16, "head_hidden": 16, "embed_dim": 8}


@pytest.fixture(scope="module")
def groups(tmp_path_factory):
    d = tmp_path_factory.mktemp("g")
    main(["data", "build", "--procedural", "48", "--variants", "4", "--out", str(d / "train.parquet"), "--seed", "1"])
    main(["data", "build", "--procedural", "12", "--variants", "4", "--out", str(d / "val.parquet"), "--seed", "2"])
    return d


def _cfg(groups, out, **kw):
    base = dict(data=str(groups / "train.parquet"), val=str(groups / "val.parquet"), out=str(out), epochs=2,
                groups_per_batch=4, warmup_steps=2, checkpoint_every=3, progress=False, encoder=TINY)
    base.update(kw)
    return TrainConfig(**base)


def _weights(run):
    return load_file(str(run / "best" / "model.safetensors")) if (run / "best").exists() else None


def _max_diff(a, b):
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def test_cli_train_writes_the_run_folder(groups, tmp_path):
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(yaml.safe_dump({"encoder": TINY, "groups_per_batch": 4, "warmup_steps": 2}))
    out = tmp_path / "run"
    summary = main(["train", "--data", str(groups / "train.parquet"), "--val", str(groups / "val.parquet"),
                    "--out", str(out), "--config", str(cfg_file), "--epochs", "2", "--no-progress", "--arch", "lstm"])
    assert summary["epochs_done"] == 2 and summary["best"]["recall@9"] > 0
    for f in ("config.json", "metrics.jsonl", "train.log", "results.json", "best/model.safetensors",
              "checkpoints/latest.json"):
        assert (out / f).exists(), f
    assert list((out / "tensorboard").glob("events.*"))
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert any(r["split"] == "val" and "recall@9" in r for r in rows)
    stored = json.loads((out / "best" / "config.json").read_text())
    assert stored["train"]["encoder"]["arch"] == "lstm" and stored["encoder"]["hidden_size"] == 16
    enc = TrajectoryEncoder.from_pretrained(out)
    assert enc.config.arch == "lstm"


def test_resume_reaches_the_same_weights(groups, tmp_path):
    full = train(_cfg(groups, tmp_path / "a", length_buckets=2))
    part = train(_cfg(groups, tmp_path / "b", length_buckets=2), interrupt_after=5)
    assert part["interrupted"]
    resumed = train(_cfg(groups, tmp_path / "b", length_buckets=2), resume=True)
    assert resumed["global_step"] == full["global_step"]
    assert _max_diff(_weights(tmp_path / "a"), _weights(tmp_path / "b")) == 0.0


@pytest.mark.parametrize("targets", ["all", "heading_class"])
def test_summary_readout_learns_resumes_and_is_not_shipped(groups, tmp_path, targets):
    """The auxiliary read-out (losses/summary.py), regression or heading classes: its error
    falls, resume is exact with it in the checkpoint, and best/ holds the encoder alone."""
    kw = dict(epochs=6, summary_weight=1.0, lr=3e-3, summary_targets=targets)
    full = train(_cfg(groups, tmp_path / "a", **kw))
    rows = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    err = [r["summary_mse" if targets == "all" else "summary_ce"] for r in rows if r["split"] == "train"]
    # (24 heading classes from the tiny 8-D z fall more slowly and noisily than the regression)
    assert len(err) >= 2 and err[-1] < (0.7 if targets == "all" else 0.95) * err[0]
    train(_cfg(groups, tmp_path / "b", **kw), interrupt_after=7)
    resumed = train(_cfg(groups, tmp_path / "b", **kw), resume=True)
    assert resumed["global_step"] == full["global_step"]
    assert _max_diff(_weights(tmp_path / "a"), _weights(tmp_path / "b")) == 0.0
    assert not any(k.startswith(("readout", "encoder.")) for k in _weights(tmp_path / "a"))
    TrajectoryEncoder.from_pretrained(tmp_path / "a")


def test_distillation_pulls_the_student_towards_its_teacher(groups, tmp_path):
    """A Bi-GRU student with a causal-GRU teacher: the KL to the teacher is logged, falls, and
    ends well below the same run's with a negligible weight; resume is exact with the teacher
    in the loop; the options are stored; a teacher that reads other features is refused."""
    teacher_run = tmp_path / "teacher"
    train(_cfg(groups, teacher_run, encoder={**TINY, "arch": "gru"}, epochs=3, lr=3e-3))
    kw = dict(encoder={**TINY, "arch": "bigru"}, epochs=4, lr=3e-3, distill_from=str(teacher_run / "best"))
    full = train(_cfg(groups, tmp_path / "a", distill_weight=5.0, **kw))
    rows = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    kl = [r["distill_kl"] for r in rows if r["split"] == "train"]
    train(_cfg(groups, tmp_path / "weak", distill_weight=1e-6, **kw))  # the same run, InfoNCE alone in effect
    weak = [json.loads(x) for x in (tmp_path / "weak" / "metrics.jsonl").read_text().splitlines()]
    kl_weak = [r["distill_kl"] for r in weak if r["split"] == "train"]
    assert len(kl) >= 2 and kl[-1] < kl[0] and kl[-1] < 0.8 * kl_weak[-1], (kl, kl_weak)
    train(_cfg(groups, tmp_path / "b", distill_weight=5.0, **kw), interrupt_after=5)
    resumed = train(_cfg(groups, tmp_path / "b", distill_weight=5.0, **kw), resume=True)
    assert resumed["global_step"] == full["global_step"]
    assert _max_diff(_weights(tmp_path / "a"), _weights(tmp_path / "b")) == 0.0
    stored = json.loads((tmp_path / "a" / "best" / "config.json").read_text())["train"]
    assert stored["distill_from"] == str(teacher_run / "best") and stored["distill_weight"] == 5.0
    with pytest.raises(InputError, match="go together"):
        _cfg(groups, tmp_path / "c", distill_weight=1.0)
    with pytest.raises(InputError, match="the teacher reads 7d"):
        train(_cfg(groups, tmp_path / "d", distill_weight=1.0, **{**kw, "encoder": {**TINY, "feature_set": "3d"}}))


@pytest.mark.parametrize("arch,pooling,slot", [("bigru", "mean_ends", 0), ("bigru", "mean_ends", 6),
                                               ("gru", "mean_last", 0)])
def test_a_wider_pooling_fine_tunes_from_a_mean_pooled_encoder_at_the_same_z(arch, pooling, slot):
    """``init_from`` a mean-pooled encoder into a run whose h-bar also holds the end outputs:
    the new columns of W_1 (and W_3) start at zero, so z is the start's to the last bit of
    float32 tolerance; the slot, if any, is carried over too. Any other difference is refused."""
    torch.manual_seed(0)
    extra = {"heading_dims": slot, "heading_hidden": 8} if slot else {}
    start = TrajectoryEncoder(EncoderConfig(arch=arch, **TINY, **extra)).eval()
    model = TrajectoryEncoder(EncoderConfig(arch=arch, pooling=pooling, **TINY, **extra)).eval()
    init_weights(model, start, "start")
    trajs = [np.random.default_rng(i).integers(0, 4, size=n) for i, n in enumerate((3, 30, 12))]
    np.testing.assert_allclose(model.embed_actions(trajs), start.embed_actions(trajs), atol=1e-6)
    assert model.head.fc1.weight.shape[1] == 2 * start.head.fc1.weight.shape[1]
    assert torch.count_nonzero(model.head.fc1.weight[:, start.config.pooled_dim:]) == 0
    with pytest.raises(InputError, match="differs from the run's"):
        init_weights(TrajectoryEncoder(EncoderConfig(arch=arch, pooling=pooling, **{**TINY, "embed_dim": 4})),
                     start, "start")


@pytest.mark.parametrize("slot", [0, 6])
def test_a_bigru_fine_tunes_from_a_causal_gru_at_the_same_z(slot):
    """``init_from`` a causal mean_last GRU into a mean_ends Bi-GRU: z is the GRU's at the
    start (trajectories of different lengths in one batch), the backward direction is the
    GRU run over the path's features from the end (its output at the first step is the GRU's
    last output on the reversed features), and its parts of h-bar are read by zero columns. A GRU with
    another pooling or another width is refused."""
    torch.manual_seed(0)
    extra = {"heading_dims": slot, "heading_hidden": 8} if slot else {}
    gru = TrajectoryEncoder(EncoderConfig(arch="gru", pooling="mean_last", **TINY, **extra)).eval()
    model = TrajectoryEncoder(EncoderConfig(arch="bigru", pooling="mean_ends", **TINY, **extra)).eval()
    init_weights(model, gru, "gru")
    trajs = [np.random.default_rng(i).integers(0, 4, size=n) for i, n in enumerate((3, 30, 12))]
    np.testing.assert_allclose(model.embed_actions(trajs), gru.embed_actions(trajs), atol=1e-6)
    H = TINY["hidden_size"]
    with torch.no_grad():
        x, lengths = model.featurize(trajs)
        h = model.backbone(x, lengths)  # (B, T, 2H)
        for i, actions in enumerate(trajs):  # the backward direction at step 0 has read the path from its end
            xr, lr = gru.featurize([actions])
            ref = gru.backbone(xr.flip(1), lr)[0, -1]
            torch.testing.assert_close(h[i, 0, H:], ref, atol=1e-5, rtol=1e-5)
    W1 = model.head.fc1.weight
    assert torch.count_nonzero(W1[:, H:2 * H]) == 0 and torch.count_nonzero(W1[:, 3 * H:]) == 0
    fresh = TrajectoryEncoder(EncoderConfig(arch="bigru", pooling="mean_ends", **TINY, **extra)).eval()
    init_weights(fresh, gru, "gru", backward_init=0.5)  # the backward reads start at half their fresh init
    W1 = fresh.head.fc1.weight
    assert torch.count_nonzero(W1[:, H:2 * H]) == W1[:, H:2 * H].numel()
    torch.testing.assert_close(W1[:, :H], gru.head.fc1.weight[:, :H], rtol=0, atol=0)
    assert not np.allclose(fresh.embed_actions(trajs), gru.embed_actions(trajs), atol=1e-3)
    with pytest.raises(InputError, match="backward_init needs init_from"):
        TrainConfig(data="x.parquet", backward_init=0.5)
    with pytest.raises(InputError, match="backward_init is for a Bi-GRU run"):
        init_weights(TrajectoryEncoder(gru.config), gru, "gru", backward_init=0.5)
    for bad in (EncoderConfig(arch="gru", pooling="mean", **TINY, **extra),
                EncoderConfig(arch="gru", pooling="mean_last", **{**TINY, "embed_dim": 4}, **extra)):
        with pytest.raises(InputError, match="starts from a causal GRU only"):
            init_weights(model, TrajectoryEncoder(bad), "gru")


def test_a_heading_slot_fine_tunes_from_an_encoder_without_one(groups, tmp_path):
    """``init_from`` a slotless encoder into a run that adds the slot: every shared weight
    starts as the source's, the slot's read-out trains (its cross-entropy falls), ``freeze``
    keeps the rest exactly as it was, and the result loads with the slot; a run whose other
    options differ is still refused."""
    train(_cfg(groups, tmp_path / "base", epochs=1))
    start = TrajectoryEncoder.from_pretrained(tmp_path / "base")
    slot = {**TINY, "heading_dims": 24, "heading_hidden": 8, "heading_scale": 0.1}
    kw = dict(encoder=slot, init_from=str(tmp_path / "base"), summary_weight=1.0, summary_targets="heading_class",
              lr=1e-2, epochs=6, log_every=1)
    model = TrajectoryEncoder(TrainConfig(**{**_cfg(groups, tmp_path / "x").to_dict(), **kw}).encoder)
    init_weights(model, start, "base")
    got, ref = model.state_dict(), start.state_dict()
    assert set(got) - set(ref) == {f"head.fc{i}.{w}" for i in (3, 4) for w in ("weight", "bias")}
    assert all(torch.equal(got[k], ref[k]) for k in ref)
    train(_cfg(groups, tmp_path / "slot", **kw, freeze=["backbone", "head.fc1", "head.fc2"]))
    rows = [json.loads(x) for x in (tmp_path / "slot" / "metrics.jsonl").read_text().splitlines()]
    ce = [r["summary_ce"] for r in rows if r["split"] == "train"]
    assert len(ce) == 72 and sum(ce[-12:]) < 0.8 * sum(ce[:12])  # the last epoch's mean against the first's
    tuned = TrajectoryEncoder.from_pretrained(tmp_path / "slot")
    assert tuned.config.heading_dims == 24 and tuned.embed_actions([[1, 2, 0]]).shape == (1, TINY["embed_dim"] + 24)
    assert all(torch.equal(tuned.state_dict()[k], ref[k]) for k in ref)
    # the slot may start again reading the last row's heading: all but W_3, W_4 carried over
    heading = TrajectoryEncoder(EncoderConfig(**{**slot, "slot_input": "heading"}))
    init_weights(heading, tuned, "slot")
    new, old = heading.state_dict(), tuned.state_dict()
    assert new["head.fc3.weight"].shape == (8, 2)
    assert all(torch.equal(new[k], old[k]) for k in old if not k.startswith(("head.fc3.", "head.fc4.")))
    with pytest.raises(InputError, match="'head.fc9' names no parameter"):
        train(_cfg(groups, tmp_path / "bad", **kw, freeze=["head.fc9"]))
    with pytest.raises(InputError, match="nothing would train"):
        train(_cfg(groups, tmp_path / "bad", **kw, freeze=["backbone", "head"]))
    with pytest.raises(InputError, match="differs"):
        train(_cfg(groups, tmp_path / "bad", **{**kw, "encoder": {**slot, "hidden_size": 8}}))


def test_a_heading_slot_without_its_read_out_is_refused(groups, tmp_path):
    with pytest.raises(InputError, match="heading_dims needs summary_targets heading_class"):
        _cfg(groups, tmp_path / "r", encoder={**TINY, "heading_dims": 24})
    with pytest.raises(InputError, match="heading_dims is 4; training needs 24"):
        _cfg(groups, tmp_path / "r", encoder={**TINY, "heading_dims": 4}, summary_weight=1.0,
             summary_targets="heading_class")
    with pytest.raises(InputError, match="heading_grad is for an encoder with a heading slot"):
        _cfg(groups, tmp_path / "r", heading_grad=0.5)


def test_resume_a_run_from_before_an_option_existed(groups, tmp_path):
    """A run stored before an option was added resumes when the option is at its default
    (how the run behaved), and is refused when it is not."""
    train(_cfg(groups, tmp_path / "a"), interrupt_after=4)
    cfg_file = tmp_path / "a" / "config.json"
    stored = json.loads(cfg_file.read_text())
    del stored["train"]["summary_weight"], stored["train"]["encoder"]["pooling"]  # options added later
    cfg_file.write_text(json.dumps(stored))
    with pytest.raises(InputError, match="differs in summary_weight"):
        train(_cfg(groups, tmp_path / "a", summary_weight=0.5), resume=True)
    assert train(_cfg(groups, tmp_path / "a"), resume=True)["global_step"] == 2 * 12


def test_two_processes_match_one_with_the_same_global_batch(groups, tmp_path):
    """torchrun with 2 gloo ranks x 4 groups == 1 process accumulating 2 x 4 groups."""
    common = ["--data", str(groups / "train.parquet"), "--epochs", "1", "--groups-per-batch", "4",
              "--warmup-steps", "2", "--no-progress", "--threads", "1"]
    cfg_file = tmp_path / "tiny.yaml"
    cfg_file.write_text(yaml.safe_dump({"encoder": TINY}))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    one = subprocess.run([sys.executable, "-m", "bitnav", "train", *common, "--config", str(cfg_file),
                          "--accum-steps", "2", "--out", str(tmp_path / "one")], capture_output=True, text=True, env=env)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                          free_port(), "-m", "bitnav", "train", *common, "--config", str(cfg_file),
                          "--out", str(tmp_path / "two")], capture_output=True, text=True, env=env)
    assert two.returncode == 0, two.stderr[-2000:]
    r1 = json.loads((tmp_path / "one" / "results.json").read_text())
    r2 = json.loads((tmp_path / "two" / "results.json").read_text())
    assert r1["global_step"] == r2["global_step"] == 48 // 8
    assert _max_diff(_weights(tmp_path / "one"), _weights(tmp_path / "two")) < 1e-5


def test_bad_training_inputs(groups, tmp_path):
    for args, msg in [
        (["train", "--out", str(tmp_path / "x")], "--data is required"),
        (["train", "--data", str(tmp_path / "missing.parquet"), "--out", str(tmp_path / "x")], "file not found"),
        (["train", "--resume", str(tmp_path / "nothing")], "not a run folder"),
    ]:
        r = subprocess.run([sys.executable, "-m", "bitnav", *args], capture_output=True, text=True)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_patience_stops_a_run_once_the_best_has_stood(groups, tmp_path, monkeypatch):
    """With ``patience`` p a run stops after p validations that do not beat the best, keeps
    best/ from the best step, and stays stopped when resumed."""
    import bitnav.training.loop as loop

    figures = iter([0.5, 0.7, 0.6, 0.6, 0.9, 0.9, 0.9])
    monkeypatch.setattr(loop, "evaluate_encoder", lambda *a, **k: {"recall@9": next(figures)})
    cfg = _cfg(groups, tmp_path / "p", epochs=7, patience=2)
    summary = train(cfg)
    spe = summary["global_step"] // 4  # validations at the ends of epochs 1..4: 0.5, 0.7, 0.6, 0.6
    assert summary["stopped_early"] and summary["best_step"] == 2 * spe and summary["epochs_done"] == 4
    again = train(cfg, resume=True)
    assert again["global_step"] == summary["global_step"] and again["stopped_early"]
