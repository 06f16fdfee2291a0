"""SIGKILL and resume: three kills, one of them in the middle of a checkpoint write, and the
resumed run still reaches the uninterrupted run's weights bit for bit.

Each kill is deterministic: the training process runs under a small wrapper that SIGKILLs
itself at a chosen point (half-way through writing a checkpoint's tensors, or in the middle of
an optimiser step), the way an out-of-memory killer or a pulled plug would stop it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest
import yaml
from safetensors.torch import load_file

from bitnav.cli.main import main

TINY = {"hidden_size": 16, "head_hidden": 16, "embed_dim": 8}

# Runs `bitnav train ARGS` and SIGKILLs itself at the point named by the first argument:
#   write:N  half-way through the N-th safetensors write of a checkpoint (a partial file on disk)
#   step:N   at the start of the N-th optimiser step of this process
WRAPPER = textwrap.dedent("""
    import os, runpy, signal, sys
    import bitnav.training.checkpoint as ck
    import bitnav.training.loop as loop
    kind, n = sys.argv[1].split(":")
    n, calls = int(n), {"write": 0, "step": 0}
    real_save, real_step = ck.save_file, loop.train_step

    def save_file(tensors, filename, metadata=None):
        calls["write"] += 1
        if kind == "write" and calls["write"] == n:
            real_save(tensors, filename, metadata=metadata)
            with open(filename, "r+b") as f:  # leave the file half-written, as a kill mid-write does
                f.truncate(os.path.getsize(filename) // 2)
            os.kill(os.getpid(), signal.SIGKILL)
        return real_save(tensors, filename, metadata=metadata)

    def train_step(*a, **k):
        calls["step"] += 1
        if kind == "step" and calls["step"] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        return real_step(*a, **k)

    ck.save_file, loop.train_step = save_file, train_step
    sys.argv = ["bitnav", *sys.argv[2:]]
    runpy.run_module("bitnav", run_name="__main__")
""")


@pytest.fixture(scope="module")
def groups(tmp_path_factory):
    d = tmp_path_factory.mktemp("g")
    main(["data", "build", "--procedural", "48", "--variants", "4", "--out", str(d / "train.parquet"), "--seed", "1"])
    return d


def _train(groups, tmp_path, out, *extra, kill: str | None = None) -> subprocess.CompletedProcess:
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({"encoder": TINY, "groups_per_batch": 4, "warmup_steps": 2, "epochs": 3,
                                   "checkpoint_every": 4, "log_every": 2, "threads": 1}))
    args = ["train", "--no-progress", *extra] if extra and extra[0] == "--resume" else \
        ["train", "--data", str(groups / "train.parquet"), "--config", str(cfg), "--out", str(out), "--no-progress",
         *extra]
    cmd = [sys.executable, "-c", WRAPPER, kill, *args] if kill else [sys.executable, "-m", "bitnav", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_three_kills_one_mid_checkpoint_then_resume_is_bit_identical(groups, tmp_path):
    full = _train(groups, tmp_path, tmp_path / "full")
    assert full.returncode == 0, full.stderr[-2000:]

    run = tmp_path / "killed"
    # 1: killed half-way through the second checkpoint's second file (its optimiser tensors;
    #    a checkpoint writes model.safetensors, then optimizer.safetensors)
    r = _train(groups, tmp_path, run, kill="write:4")
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["step"] == 4  # the first one stands
    # 2 and 3: resumed, and killed again in the middle of optimiser steps
    for kill in ("step:3", "step:6"):
        r = _train(groups, tmp_path, run, "--resume", str(run), kill=kill)
        assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    # and finished
    r = _train(groups, tmp_path, run, "--resume", str(run))
    assert r.returncode == 0, r.stderr[-2000:]

    a, b = load_file(str(tmp_path / "full" / "best" / "model.safetensors")), load_file(str(run / "best" / "model.safetensors"))
    assert a.keys() == b.keys() and all(bool((a[k] == b[k]).all()) for k in a)
    done = json.loads((run / "results.json").read_text())
    assert done["global_step"] == json.loads((tmp_path / "full" / "results.json").read_text())["global_step"] == 36
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["split"] == "train"][-1] == 36


def test_a_fresh_run_killed_before_its_first_checkpoint_cannot_be_resumed_as_the_old_one(groups, tmp_path):
    """--force clears an old run; the new run, killed before its first checkpoint, leaves
    nothing that --resume could mistake for either run."""
    run = tmp_path / "run"
    assert _train(groups, tmp_path, run).returncode == 0  # the old run, finished
    r = _train(groups, tmp_path, run, "--force", kill="step:2")
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    assert not (run / "results.json").exists() and not (run / "best").exists()  # the old run is gone
    r = _train(groups, tmp_path, run, "--resume", str(run))
    assert r.returncode == 2 and "nothing to resume" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]


def test_a_copied_run_resumes_in_the_copy_and_leaves_the_original_alone(groups, tmp_path):
    """A run folder copied elsewhere (a shipped resume folder, a backup) continues where it is
    now, not in the folder its stored configuration names."""
    import shutil

    run = tmp_path / "first"
    r = _train(groups, tmp_path, run, kill="step:6")
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    step = json.loads((run / "checkpoints" / "latest.json").read_text())["step"]
    copy = tmp_path / "elsewhere" / "copy"
    shutil.copytree(run, copy)
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    r = _train(groups, tmp_path, copy, "--resume", str(copy))
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((copy / "results.json").read_text())["global_step"] == 36
    assert json.loads((copy / "config.json").read_text())["train"]["out"] == str(copy)
    assert not (run / "results.json").exists() and not (run / "best").exists()
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["step"] == step
