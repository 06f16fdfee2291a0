import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VLNCE = Path(os.environ.get("BITNAV_DATA") or ROOT.parent / "shared" / "data" / "r2r_vlnce_v1-3")


@pytest.fixture(scope="session")
def vlnce_root() -> Path:
    if not (VLNCE / "val_unseen" / "val_unseen.json.gz").exists():
        pytest.skip(f"VLN-CE data not found at {VLNCE}")
    return VLNCE


def free_port() -> str:
    """A TCP port nothing listens on now, for torchrun's rendezvous (a fixed one collides
    with any other run of the suite on the same machine)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])
