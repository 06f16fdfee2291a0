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


PROJECTORS = sorted(p.name for p in MODELS.iterdir() if (p / "projector.safetensors").exists()) if MODELS.exists() else []


def _encoder_of(projector_dir: Path) -> Path:
    """The shipped encoder folder whose weights the projector was aligned to (by digest)."""
    from bitnav.bridge.alignment import file_sha256

    cfg = json.loads((projector_dir / "projector_config.json").read_text())["projector"]
    sha = cfg.get("encoder_sha256")
    if cfg["input"] == "summary" or not sha:  # the summary vector needs only the encoder's kinematics
        return MODELS / ENCODERS[0]
    found = [MODELS / n for n in ENCODERS if file_sha256(MODELS / n / "model.safetensors") == sha]
    assert found, f"{projector_dir.name}: no shipped encoder has the weights it was aligned to"
    return found[0]


def test_shipped_projector_matches_its_encoder():
    from bitnav.bridge.alignment import check_projector_encoder
    from bitnav.bridge.projector import TrajectoryProjector
    from bitnav.models.api import shipped_model

    proj = shipped_model("projector")
    if not (proj / "projector.safetensors").exists():
        pytest.skip("no shipped projector")
    check_projector_encoder(shipped_model("projector_encoder"), TrajectoryProjector.from_pretrained(proj))


@pytest.mark.parametrize("name", [p for p in PROJECTORS if (MODELS / p / "fixed_input.json").exists()])
def test_shipped_projector_on_its_fixed_input(name):
    """Every projector folder on the fixed input, through the encoder it was aligned to."""
    from bitnav.bridge.projector import TrajectoryProjector
    from bitnav.models.card import projector_fixed_input_record

    proj = MODELS / name
    stored = json.loads((proj / "fixed_input.json").read_text())
    got = projector_fixed_input_record(TrajectoryEncoder.from_pretrained(_encoder_of(proj)),
                                       TrajectoryProjector.from_pretrained(proj))
    np.testing.assert_allclose(got["norm"], stored["norm"], rtol=1e-3)
    np.testing.assert_allclose(got["first"], stored["first"], atol=2e-4)


NAVIGATORS = sorted(p.name for p in MODELS.iterdir() if (p / "nav_config.json").exists()) if MODELS.exists() else []


def test_the_trained_navigators_are_shipped():
    from bitnav.evaluation.navigation_run import NAV_MODELS, shipped_navigators

    assert set(NAV_MODELS) <= set(NAVIGATORS)
    assert [p.name for p in shipped_navigators()] == list(NAV_MODELS)  # the default table's rows, in order
    setups = [json.loads((MODELS / n / "nav_config.json").read_text())["nav"]["setup"] for n in NAV_MODELS]
    assert sorted(setups) == sorted(["bite", "summary", "no_history", "text_history", "bite_only"])


@pytest.mark.parametrize("name", NAVIGATORS)
def test_shipped_navigator_matches_its_encoder(name):
    """Its encoder resolves from any checkout, and the projector was trained on its weights."""
    from bitnav.bridge.alignment import check_projector_encoder
    from bitnav.bridge.projector import TrajectoryProjector
    from bitnav.evaluation.navigation_run import _encoder_of

    cfg = json.loads((MODELS / name / "nav_config.json").read_text())["nav"]
    assert "/" not in cfg["checkpoint"]  # a shipped folder name, not a path of the machine that trained it
    check_projector_encoder(_encoder_of(cfg), TrajectoryProjector.from_pretrained(MODELS / name))
    assert (MODELS / name / "lora" / "adapter_model.safetensors").exists() == bool(cfg["lora_rank"])


def test_the_robot_loop_example_runs_the_shipped_navigator():
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "examples" / "navigate.py"), "--max-steps", "3"],
                          capture_output=True, text=True, timeout=600, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("step ")]
    assert 1 <= len(lines) <= 3 and all("forward" in ln and "stop" in ln for ln in lines)
