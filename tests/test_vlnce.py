import gzip
import json

import numpy as np
import pytest

from bitnav.data.vlnce import (
    group_by_path,
    gt_poses,
    habitat_to_planar,
    heading_from_quaternion,
    load_episodes,
    load_ground_truth,
)
from bitnav.errors import InputError
from bitnav.features import integrate_actions, motion_features, motion_features_from_poses


def test_real_splits_have_the_documented_paths(vlnce_root):
    assert len(group_by_path(load_episodes(vlnce_root, "val_unseen"))) == 613
    assert len(group_by_path(load_episodes(vlnce_root, "train"))) == 3603


def test_dead_reckoned_gt_reaches_the_gt_location(vlnce_root):
    """Quaternion heading, (-sin, -cos) forward and +15 deg left: ideal dead reckoning of
    the official actions ends at the official final location (median 4e-6 m)."""
    eps = load_episodes(vlnce_root, "val_unseen")
    gts = load_ground_truth(vlnce_root, "val_unseen")
    diffs = []
    for ep in eps:
        gt = gts[ep.episode_id]
        c = integrate_actions(gt.actions).c[-1]
        th0 = heading_from_quaternion(ep.start_rotation)
        rot = np.array([[np.cos(th0), -np.sin(th0)], [np.sin(th0), np.cos(th0)]])
        end = habitat_to_planar(ep.start_position) + rot @ c
        diffs.append(np.linalg.norm(end - habitat_to_planar(gt.locations[-1])))
    assert np.median(diffs) < 1e-4
    assert np.percentile(diffs, 90) < 0.1
    assert max(diffs) < 0.5


def test_gt_locations_give_features_close_to_ideal(vlnce_root):
    eps = load_episodes(vlnce_root, "val_unseen")[:50]
    gts = load_ground_truth(vlnce_root, "val_unseen")
    for ep in eps:
        gt = gts[ep.episode_id]
        measured = motion_features_from_poses(gt_poses(ep, gt), gt.actions)
        ideal = motion_features(gt.actions)
        assert measured.shape == ideal.shape
        np.testing.assert_allclose(measured[:, 2:], ideal[:, 2:], atol=1e-5)  # heading and flags exact
        assert np.abs(measured[:, :2] - ideal[:, :2]).max() < 1.0  # positions drift only by sliding


def _write(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as f:
        json.dump(obj, f)


def _episode(i, traj=None):
    return {"episode_id": i, "trajectory_id": traj if traj is not None else i, "scene_id": "s",
            "start_position": [0.0, 0.0, 0.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
            "goals": [{"position": [0.0, 0.0, -2.0], "radius": 3.0}],
            "reference_path": [[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, -2.0]],
            "instruction": {"instruction_text": "go"}}


def test_rxr_habitat_layout(tmp_path):
    _write(tmp_path / "val_unseen" / "val_unseen_guide.json.gz", {"episodes": [_episode(1), _episode(2, 1)]})
    _write(tmp_path / "val_unseen" / "val_unseen_guide_gt.json.gz",
           {"1": {"actions": [1, 1, 0], "locations": [[0, 0, 0], [0, 0, -0.25], [0, 0, -0.5]], "forward_steps": 2}})
    eps = load_episodes(tmp_path, "val_unseen")
    assert [e.trajectory_id for e in eps] == ["1", "1"]
    assert load_ground_truth(tmp_path, "val_unseen")["1"].forward_steps == 2


@pytest.mark.parametrize("mutate,match", [
    (lambda e: e.pop("reference_path"), "missing field 'reference_path'"),
    (lambda e: e.__setitem__("start_position", [0.0, float("nan"), 0.0]), "NaN or infinite"),
    (lambda e: e.__setitem__("start_rotation", [0, 1]), "shape"),
])
def test_bad_episode_fields_name_file_and_episode(tmp_path, mutate, match):
    ep = _episode(7)
    mutate(ep)
    _write(tmp_path / "x" / "x.json.gz", {"episodes": [ep]})
    with pytest.raises(InputError, match=match) as e:
        load_episodes(tmp_path, "x")
    assert "x.json.gz" in str(e.value) and "episode 7" in str(e.value)


def test_not_vlnce_truncated_and_missing_gt(tmp_path):
    _write(tmp_path / "a" / "a.json.gz", {"foo": []})
    with pytest.raises(InputError, match="not a VLN-CE episodes file"):
        load_episodes(tmp_path, "a")
    (tmp_path / "b").mkdir()
    raw = gzip.compress(json.dumps({"episodes": [_episode(1)]}).encode())
    (tmp_path / "b" / "b.json.gz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="truncated or corrupt gzip"):
        load_episodes(tmp_path, "b")
    _write(tmp_path / "c" / "c.json.gz", {"episodes": [_episode(1)]})
    with pytest.raises(InputError, match="ground-truth file not found"):
        load_ground_truth(tmp_path, "c")
    _write(tmp_path / "c" / "c_gt.json.gz", {"1": {"actions": [1, 9, 0]}})
    with pytest.raises(InputError, match="episode 1: unknown action id 9"):
        load_ground_truth(tmp_path, "c")
    with pytest.raises(InputError, match="no .* episodes file"):
        load_episodes(tmp_path, "nope")
