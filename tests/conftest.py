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
