"""Offline by default: the demo path runs with networking blocked, and a hub id is the only
thing that would download (here: refused in one line, since the hub is unreachable)."""

import os
import subprocess
import sys

BLOCK = """
import socket
def _blocked(*a, **k):
    raise OSError("network blocked by the test")
socket.socket.connect = _blocked
socket.create_connection = _blocked
import sys
from bitnav.cli.main import main
sys.exit(main())
"""


def _run(args, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", BLOCK, *args], capture_output=True, text=True, env=env,
                          cwd=tmp_path)


def test_quick_demo_runs_with_the_network_blocked(tmp_path):
    r = _run(["demo", "--quick", "--out", str(tmp_path / "demo"), "--no-progress"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "demo" / "report.html").exists()


def test_a_hub_id_is_looked_up_only_when_named_and_fails_in_one_line(tmp_path):
    r = _run(["embed", "--checkpoint", "someone/bite-encoder", "--trajectories", "none.jsonl",
              "--out", str(tmp_path / "e.npy")], tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "someone/bite-encoder" in r.stderr and "Traceback" not in r.stderr
