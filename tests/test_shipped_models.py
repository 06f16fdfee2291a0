"""Every shipped model on a fixed input: the same numbers as when it was shipped, and the README's
cross-source figure of the default encoder recomputed on the real data."""

import json
from pathlib import Path

import numpy as np
import pytest

from bitnav.models import TrajectoryEncoder
from bitnav.models.card import fixed_input_record

MODELS = Path(__file__).resolve().parents[1] / "models"
ENCODERS = sorted(p.name for p in MODELS.iterdir() if (p / "model.safetensors").exists()) if MODELS.exists() else []


@pytest.mark.parametrize("name", ENCODERS)
def test_shipped_encoder_on_its_fixed_input(name):
    stored = json.loads((MODELS / name / "fixed_input.json").read_text())
    got = fixed_input_record(TrajectoryEncoder.from_pretrained(MODELS / name))
    assert got["lengths"] == stored["lengths"]
    np.testing.assert_allclose(got["z"], stored["z"], atol=2e-5)
    np.testing.assert_allclose(got["pooled_sum"], stored["pooled_sum"], rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("name", ENCODERS)
def test_shipped_encoder_reproduces_its_cross_source_figure(name, vlnce_root):
    from bitnav.evaluation.cross_source import cross_source_benchmark, real_executions

    stored = json.loads((MODELS / name / "cross_source.json").read_text())
    key = next(iter(stored["checkpoints"]))
    ex = real_executions(vlnce_root, "val_unseen", ["greedy"], progress=False)
    got = cross_source_benchmark({key: TrajectoryEncoder.from_pretrained(MODELS / name)}, ex, ("z",))
    assert abs(got["policies"]["greedy"][f"{key}/z"]["top1"] - stored["policies"]["greedy"][f"{key}/z"]["top1"]) < 1e-9
    assert got["policies"]["greedy"]["end_pose"]["top1"] == stored["policies"]["greedy"]["end_pose"]["top1"]


def test_shipped_projector_matches_its_encoder():
    from bitnav.bridge.alignment import check_projector_encoder
    from bitnav.bridge.projector import TrajectoryProjector
    from bitnav.models.api import shipped_model

    proj = shipped_model("projector")
    if not (proj / "projector.safetensors").exists():
        pytest.skip("no shipped projector")
    check_projector_encoder(shipped_model("projector_encoder"), TrajectoryProjector.from_pretrained(proj))


def test_shipped_projector_on_its_fixed_input():
    from bitnav.bridge.projector import TrajectoryProjector
    from bitnav.models.api import shipped_model
    from bitnav.models.card import projector_fixed_input_record

    proj = shipped_model("projector")
    if not (proj / "fixed_input.json").exists():
        pytest.skip("no shipped projector")
    stored = json.loads((proj / "fixed_input.json").read_text())
    got = projector_fixed_input_record(TrajectoryEncoder.from_pretrained(shipped_model("projector_encoder")),
                                       TrajectoryProjector.from_pretrained(proj))
    np.testing.assert_allclose(got["norm"], stored["norm"], rtol=1e-3)
    np.testing.assert_allclose(got["first"], stored["first"], atol=2e-4)
