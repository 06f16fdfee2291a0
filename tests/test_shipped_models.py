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
    from bitnav.bridge.pairing import file_sha256

    cfg = json.loads((projector_dir / "projector_config.json").read_text())["projector"]
    sha = cfg.get("encoder_sha256")
    if cfg["input"] == "summary" or not sha:  # the summary vector needs only the encoder's kinematics
        return MODELS / ENCODERS[0]
    found = [MODELS / n for n in ENCODERS if file_sha256(MODELS / n / "model.safetensors") == sha]
    assert found, f"{projector_dir.name}: no shipped encoder has the weights it was aligned to"
    return found[0]


def test_shipped_projector_matches_its_encoder():
    from bitnav.bridge.pairing import check_projector_encoder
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


def test_the_shipped_table_names_every_model_folder():
    """models/ holds the shipped set and nothing else; the QA projector and every navigator pair with the default (the robot pair with its own encoder, by digest)."""
    from bitnav.bridge.pairing import encoder_config_sha, encoder_sha
    from bitnav.models.api import SHIPPED

    folders = {p.name for p in MODELS.iterdir() if p.is_dir()}
    assert folders == set(SHIPPED.values()) and len(folders) <= 12
    assert not any((MODELS / f / "resume").exists() for f in folders)  # no optimiser states
    default = encoder_sha(MODELS / SHIPPED["default"])
    proj = json.loads((MODELS / SHIPPED["projector"] / "projector_config.json").read_text())["projector"]
    assert proj["encoder_sha256"] == default
    for name in NAVIGATORS:  # a navigator names its encoder; its projector records that encoder's digest
        cfg = json.loads((MODELS / name / "nav_config.json").read_text())["nav"]
        if cfg["setup"] != "summary":
            p = json.loads((MODELS / name / "projector_config.json").read_text())["projector"]
            assert p["encoder_sha256"] == encoder_sha(MODELS / cfg["checkpoint"]), name
            assert p["encoder_config_sha256"] == encoder_config_sha(MODELS / cfg["checkpoint"]), name
    assert proj["encoder_config_sha256"] == encoder_config_sha(MODELS / SHIPPED["default"])


def test_the_trained_navigators_are_shipped():
    from bitnav.evaluation.navigation_run import NAV_MODELS, shipped_navigators

    assert set(NAV_MODELS) <= set(NAVIGATORS)
    assert [p.name for p in shipped_navigators()] == list(NAV_MODELS)  # the default table's rows, in order
    setups = [json.loads((MODELS / n / "nav_config.json").read_text())["nav"]["setup"] for n in NAV_MODELS]
    assert sorted(setups) == sorted(["bite", "summary", "no_history", "text_history", "bite_only"])


@pytest.mark.parametrize("name", NAVIGATORS)
def test_shipped_navigator_matches_its_encoder(name):
    """Its encoder resolves from any checkout, and the projector was trained on its weights."""
    from bitnav.bridge.pairing import check_projector_encoder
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
    done = subprocess.run([sys.executable, str(root / "examples" / "navigate.py"), "--max-steps", "3",
                           "--episode", "266"], capture_output=True, text=True, timeout=600, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("step ")]
    assert 1 <= len(lines) <= 3 and all("forward" in ln and "stop" in ln for ln in lines)
    assert "(the best in the closed loop)" in done.stdout and "walked " in done.stdout
    assert "episode 266: its path ends" in done.stdout  # where the robot ended, against the official path's end
    bad = subprocess.run([sys.executable, str(root / "examples" / "navigate.py"), "--episode", "no-such"],
                         capture_output=True, text=True, timeout=600, cwd=root)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_the_noisy_odometry_example_asks_q1_along_the_path():
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "examples" / "noisy_odometry.py"), "--model", "harsh",
                           "--every", "20"], capture_output=True, text=True, timeout=600, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("step ")]
    assert len(lines) >= 2 and all("model says" in ln and "truth" in ln and "odometry off by" in ln for ln in lines)
    assert "pair projector_smollm2_robot (7d_cmd features)" in done.stdout  # a robot's loop loads the robot pair


def test_one_call_loads_the_shipped_pair_and_asks_as_the_projector_was_aligned(smollm2):
    import torch

    from bitnav import TrajectoryLM
    from bitnav.bridge.pairing import encoder_sha
    from bitnav.bridge.prompts import user_text
    from bitnav.models.api import SHIPPED, shipped_model

    tlm = TrajectoryLM.from_pretrained(shipped_model("projector"), lm=smollm2)
    assert tlm.projector.config.encoder_sha256 == encoder_sha(shipped_model(SHIPPED["default"]))
    actions = [1] * 6 + [2] * 6 + [1] * 3
    memory = tlm.memory()
    memory.extend(actions)
    reply = tlm.ask(memory, "Which way are you facing?", last_action="forward", bf16=False)
    # the reference: the prompt of the QA protocol, the batch encoder's vector
    prompt = tlm.format_prompt(user_text("bite", "Which way are you facing?", actions=actions))
    e = tlm.trajectory_vectors([actions])
    assert torch.allclose(e, tlm.projector(memory.embedding(tlm.projector.config.input)[None]), atol=1e-4)
    assert reply == tlm.generate([prompt], e)[0] and reply


def test_a_pair_whose_encoder_left_the_checkout_names_it_and_how_to_restore_it(tmp_path):
    import shutil

    from bitnav import TrajectoryLM
    from bitnav.errors import InputError
    from bitnav.models.api import shipped_model

    proj = tmp_path / "projector"
    shutil.copytree(shipped_model("projector"), proj)
    cfg = json.loads((proj / "projector_config.json").read_text())
    cfg["align"]["checkpoint"] = "models/bite_r2r_7d_gru_gone"
    (proj / "projector_config.json").write_text(json.dumps(cfg))
    with pytest.raises(InputError, match=r"bite_r2r_7d_gru_gone.*git checkout COMMIT -- models/bite_r2r_7d_gru_gone"):
        TrajectoryLM.from_pretrained(proj, lm="no-such-lm")  # refused before any language model loads
