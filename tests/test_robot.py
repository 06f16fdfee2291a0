"""The robot's motion model (bitnav.data.robot) and `bitnav eval robustness` (issue 56).

- ``exact`` executes the commands on the lattice: true and measured poses are the lattice's
  dead reckoning, and their features are the lattice features.
- Each noise term has the spread it states (checked on many steps against its formula), a
  cut step is shorter, odometry that counts wheel turns reports the commanded distance, and
  the drift grows with distance.
- One seed, one execution; unknown presets and bad numbers are one line.
- The evaluation on real val_unseen paths writes its three files, and on ``exact`` the memory
  on measured poses scores what it scores on the commands.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bitnav.cli.main import main
from bitnav.data.procedural import random_trajectories
from bitnav.data.robot import PRESETS, MotionModel, execute, get_model, scaled
from bitnav.errors import InputError
from bitnav.features.actions import FORWARD, TURN_LEFT
from bitnav.features.motion import integrate_actions, motion_features, motion_features_from_poses


def test_exact_is_the_lattice():
    for a in random_trajectories(5, seed=3):
        e = execute(a, "exact", seed=9)
        st = integrate_actions(a)
        assert np.allclose(e.true_poses[1:, :2], st.c) and np.allclose(e.true_poses[1:, 2], st.theta)
        assert np.array_equal(e.true_poses, e.measured_poses)
        assert np.abs(motion_features_from_poses(e.measured_poses, a) - motion_features(a)).max() < 1e-6


def test_each_noise_term_has_its_stated_spread():
    n = 20000
    fwd = np.full(n, FORWARD)
    e = execute(fwd, MotionModel("d", dist_sd=0.05), seed=1)
    step = np.linalg.norm(np.diff(e.true_poses[:, :2], axis=0), axis=1)
    assert abs(step.mean() - 0.25) < 0.002 and abs(step.std() / 0.25 - 0.05) < 0.003
    turns = execute(np.full(n, TURN_LEFT), MotionModel("t", turn_sd_deg=2.0, turn_bias=0.1), seed=2)
    d = np.degrees(np.diff(turns.true_poses[:, 2]))
    assert abs(d.mean() - 16.5) < 0.05 and abs(d.std() - 2.0) < 0.05  # 15 deg x 1.1, sd 2 deg
    heading = execute(fwd, MotionModel("h", turn_sd_deg=2.0), seed=3)  # forward steps: sd / 2 of heading
    assert abs(np.degrees(np.diff(heading.true_poses[:, 2])).std() - 1.0) < 0.03


@pytest.mark.parametrize("name, fwd, fwd_rot, turn, turn_rot", [
    ("locobot", ((0.014, 0.006), (0.009, 0.005)), (0.008, 0.004), ((0.003, 0.002), (0.003, 0.003)), (0.023, 0.012)),
    ("locobot_lite", ((0.142, 0.008), (0.023, 0.008)), (0.031, 0.028), ((0.002, 0.001), (0.002, 0.002)), (0.122, 0.03)),
])
def test_the_pyrobot_presets_move_as_pyrobot_measured(name, fwd, fwd_rot, turn, turn_rot):
    from scipy.stats import truncnorm

    shrink = truncnorm.std(-3, 3)  # a normal truncated at 3 sd keeps its mean and this share of its sd
    n = 20000
    m = PRESETS[name]
    assert "PyRobot" in m.source and m.truncate_sd == 3.0

    def frame(e):  # each step's shift in the frame of the heading it starts with, and its turn
        d = np.diff(e.true_poses[:, :2], axis=0)
        h = e.true_poses[:-1, 2]
        along = d[:, 0] * np.cos(h) + d[:, 1] * np.sin(h)
        right = d[:, 0] * np.sin(h) - d[:, 1] * np.cos(h)
        return along, right, np.diff(e.true_poses[:, 2])

    for actions, shift, rot, base in ((np.full(n, FORWARD), fwd, fwd_rot, (0.25, 0.0)),
                                      (np.full(n, TURN_LEFT), turn, turn_rot, (0.0, math.radians(15)))):
        along, right, dtheta = frame(execute(actions, m, seed=11))
        for got, (mean, var), at in ((along, shift[0], base[0]), (right, shift[1], 0.0), (dtheta, rot, base[1])):
            sd = math.sqrt(var)
            if actions[0] == TURN_LEFT and got is dtheta:  # a turn turns at least 5 % of its angle: the floor
                assert got.min() >= 0.05 * math.radians(15) - 1e-12
                continue
            assert abs(got.mean() - (at + mean)) < 4 * sd / math.sqrt(n)
            assert abs(got.std() - sd * shrink) < 0.03 * sd
            assert np.abs(got - at - mean).max() <= 3 * sd + 1e-9
    e = execute(np.full(50, FORWARD), m, seed=3)
    assert np.array_equal(e.true_poses, e.measured_poses)  # its odometry reads the true pose


def test_collisions_shorten_steps_and_blind_odometry_reports_the_command():
    fwd = np.full(4000, FORWARD)
    e = execute(fwd, MotionModel("c", collision_p=0.25, collision_keep=(0.0, 0.5)), seed=4)
    true_step = np.linalg.norm(np.diff(e.true_poses[:, :2], axis=0), axis=1)
    seen_step = np.linalg.norm(np.diff(e.measured_poses[:, :2], axis=0), axis=1)
    cut = true_step < 0.25 - 1e-9
    assert abs(cut.mean() - 0.25) < 0.03 and true_step[cut].max() <= 0.125 + 1e-9
    assert np.allclose(seen_step, 0.25)  # wheel counters cannot see the bump
    seeing = execute(fwd, MotionModel("c", collision_p=0.25, slip_blind=False), seed=4)
    assert np.allclose(np.linalg.norm(np.diff(seeing.measured_poses[:, :2], axis=0), axis=1), true_step)


def test_odometry_drift_grows_with_distance():
    fwd = np.full(400, FORWARD)  # 100 m straight
    e = execute(fwd, MotionModel("k", odo_drift_deg_per_m=0.5), seed=5)
    assert np.allclose(e.true_poses[:, 2], 0) and math.isclose(abs(math.degrees(e.measured_poses[-1, 2])), 50.0,
                                                                rel_tol=1e-6)


def test_one_seed_one_execution_and_level_zero_is_exact():
    a = random_trajectories(1, seed=6)[0]
    harsh = get_model("harsh")
    one, two, other = execute(a, harsh, seed=7), execute(a, harsh, seed=7), execute(a, harsh, seed=8)
    assert np.array_equal(one.measured_poses, two.measured_poses)
    assert not np.array_equal(one.measured_poses, other.measured_poses)
    assert np.allclose(execute(a, scaled(harsh, 0.0), seed=7).measured_poses, execute(a, "exact").measured_poses)
    assert "issue 56" in PRESETS["act_5pct_1deg"].source
    for name in PRESETS:  # the robot encoder's training draws levels up to 3
        execute(a, scaled(get_model(name), 3.0), seed=1)


@pytest.mark.parametrize("bad", [dict(dist_sd=-0.1), dict(turn_sd_deg=float("nan")), dict(collision_p=1.5),
                                 dict(collision_keep=(0.6, 0.2)), dict(dist_bias=-1.0)])
def test_bad_models_are_one_line(bad):
    with pytest.raises(InputError, match="motion model"):
        MotionModel("bad", **bad)
    with pytest.raises(InputError, match="unknown motion model"):
        get_model("segway")


def test_eval_robustness_on_real_paths(vlnce_small, tmp_path):
    out = tmp_path / "r.json"
    res = main(["eval", "robustness", "--vlnce", str(vlnce_small), "--presets", "exact", "act_10pct_3deg",
                "--json", str(out), "--no-progress"])
    assert out.exists() and out.with_suffix(".md").exists() and (tmp_path / "r_top1.png").exists()
    stored = json.loads(out.read_text())
    assert stored["paths"] == res["paths"] >= 3 and [r["preset"] for r in stored["rows"]] == ["exact", "act_10pct_3deg"]
    exact, noisy = stored["rows"]
    enc = stored["encoder"]
    assert exact[f"{enc}/measured"] == exact[f"{enc}/commands"]  # the lattice read as poses is the lattice
    assert exact["odometry_oracle"] == exact["command_oracle"] and exact["true_end_drift_m"]["p90"] < 1e-6
    assert noisy["true_end_drift_m"]["p50"] > 0.1
    with pytest.raises(SystemExit):
        main(["eval", "robustness", "--vlnce", str(vlnce_small), "--presets", "segway", "--json", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()
    with pytest.raises(SystemExit):  # a preset that cannot scale that far fails before any work, too
        main(["eval", "robustness", "--vlnce", str(vlnce_small), "--presets", "locobot_lite", "--levels", "100",
              "--json", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()


def test_the_questions_go_through_the_pair_of_the_encoder_compared(tmp_path, capsys):
    """Without --projector the QA pair is the shipped projector aligned to the first
    --checkpoint; an encoder no shipped projector is aligned to is refused before any work."""
    from bitnav.cli.evaluate import _qa_projector
    from bitnav.models import EncoderConfig, TrajectoryEncoder
    from bitnav.models.api import shipped_model

    assert _qa_projector(None, str(shipped_model("robot"))) == str(shipped_model("robot_projector"))
    assert _qa_projector(None, str(shipped_model("default"))) == str(shipped_model("projector"))
    assert _qa_projector("elsewhere", str(shipped_model("robot"))) == "elsewhere"
    TrajectoryEncoder(EncoderConfig(hidden_size=8, head_hidden=8, embed_dim=8)).save_pretrained(tmp_path / "mine")
    with pytest.raises(SystemExit) as e:
        main(["eval", "robustness", "--checkpoint", str(tmp_path / "mine"), "--qa", "q1", "--presets", "exact",
              "--vlnce", str(tmp_path / "no_data_needed_yet"), "--json", str(tmp_path / "x.json")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "give --projector" in err, err
    assert not (tmp_path / "x.json").exists()


def test_answers_from_noiseless_poses_are_the_lattice_answers():
    from bitnav.queries import QUERIES, answer_from_poses

    trajs = random_trajectories(300, seed=11, min_length=5, max_length=124)
    for a in trajs:
        poses = execute(a, "exact").true_poses
        shifted = poses.copy()  # another world frame: rotated and moved, read in the start's
        ang = 0.7
        R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        shifted[:, :2] = poses[:, :2] @ R.T + [3.0, -2.0]
        shifted[:, 2] = poses[:, 2] + ang
        for name, q in QUERIES.items():
            assert answer_from_poses(name, a, shifted) == q.answer(np.asarray(a), q_kin()), name


def q_kin():
    from bitnav.features.actions import Kinematics

    return Kinematics()


def test_heading_classes_off_the_lattice_by_stated_ranges():
    from bitnav.queries import answer_from_poses

    a = np.array([TURN_LEFT])
    for deg, want in ((3.0, {"same"}), (7.5, {"same", "left"}), (10.0, {"left"}), (-100.0, {"right"}),
                      (175.0, {"behind"}), (-172.5, {"behind", "right"}), (180.0, {"behind"})):
        poses = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.radians(deg)]])
        assert answer_from_poses("q1", a, poses)[1] == frozenset(want), deg
    three = np.array([TURN_LEFT] * 3)  # unwrapped over the steps: more than a circle left
    net = np.array([[0.0, 0.0, math.radians(d)] for d in (0.0, 120.0, 240.0, 365.0)])
    assert answer_from_poses("net_turn", three, net)[0] == "left" and answer_from_poses("q1", three, net)[0] == "same"
    with pytest.raises(InputError, match="poses"):
        answer_from_poses("q1", a, np.zeros((3, 3)))


def test_questions_under_noise_through_the_shipped_pair(smollm2):
    """On ``exact`` the memory read from poses answers as the memory read from the commands,
    and both oracles are right everywhere; under noise the command oracle is scored against
    where the robot really turned."""
    from bitnav import TrajectoryLM
    from bitnav.evaluation.robustness import robustness_qa, robustness_qa_table
    from bitnav.models.api import shipped_model

    tlm = TrajectoryLM.from_pretrained(shipped_model("projector"), lm=smollm2)
    paths = random_trajectories(3, seed=12, min_length=40, max_length=60)
    res = robustness_qa(tlm, paths, ["exact", "harsh"], ("q1",), every=20)
    exact, harsh = res["rows"]
    assert exact["n"] == harsh["n"] == sum(len(range(20, len(a) + 1, 20)) for a in paths)
    assert exact["memory on measured poses"] == exact["memory on the commands"]
    assert exact["odometry oracle"]["accuracy"] == exact["command oracle"]["accuracy"] == 1.0
    lo, hi = harsh["odometry oracle"]["ci95"]
    assert 0 <= lo <= harsh["odometry oracle"]["accuracy"] <= hi + 1e-12 <= 1 + 1e-12
    assert "| harsh | q1 |" in robustness_qa_table(res)
    for row in res["rows"]:  # the per-prefix records give back the accuracies
        assert len(row["items"]) == len(row["true_heading_deg"]) == len(row["truth"]) == row["n"]
        for k, given in row["answers"].items():
            assert sum(a in t for a, t in zip(given, row["truth"])) == row[k]["right"]
    turned = [sum({2: 15, 3: -15}.get(int(a), 0) for a in paths[i][:t]) for i, t in exact["items"]]
    off = [abs((h - d + 180) % 360 - 180) for h, d in zip(exact["true_heading_deg"], turned)]
    assert max(off) < 1e-6 and all(-180 <= h <= 180 for h in exact["true_heading_deg"])  # the turns' sum on the lattice


def test_a_noise_sweep_draws_a_panel_per_preset(tmp_path):
    from bitnav.evaluation.robustness import plot_robustness, robustness_table

    cell = lambda v: {"top1": v, "top5": v, "mean_rank": 1.0, "map": v}  # noqa: E731
    rows = [{"preset": p, "level": lv, "a/measured": cell(0.9 / lv), "b/measured": cell(0.95), "a/commands": cell(0.97),
             "odometry_oracle": cell(0.8 / lv), "command_oracle": cell(0.96), "true_end_drift_m": {"p50": lv, "p90": 2 * lv}}
            for p in ("exact", "harsh") for lv in (1.0, 2.0)]
    result = {"paths": 5, "rows": rows}
    plot_robustness(result, ["a", "b"], tmp_path / "sweep.png")
    assert (tmp_path / "sweep.png").stat().st_size > 10_000
    table = robustness_table(result, ["a", "b"])
    assert "memory on measured poses (b)" in table and "| harsh | 2 | 0.450 | 0.950 | 0.400 |" in table


def test_q1_accuracy_by_the_distance_to_its_edges():
    from bitnav.evaluation.robustness import q1_edge_accuracy

    row = {"true_heading_deg": [0.0, 8.0, -6.5, 171.0, -179.0, 40.0, 7.4],
           "truth": [["same"], ["left"], ["same"], ["left"], ["behind"], ["left"], ["same"]],
           "answers": {"memory on measured poses": ["same", "same", "same", "behind", "behind", "left", "same"]}}
    bins = {(b["from_deg"], b["to_deg"]): (b["n"], b["accuracy"]) for b in q1_edge_accuracy(row)}
    # distances to the nearest edge: 7.5, 0.5, 1.0, 1.5, 6.5, 32.5, 0.1
    assert bins[(0.0, 2.0)] == (4, 0.5) and bins[(4.0, 7.5)] == (1, 1.0)
    assert bins[(7.5, 30.0)] == (1, 1.0) and bins[(30.0, 180.0)] == (1, 1.0) and bins[(2.0, 4.0)] == (0, None)


def test_near_heading_edge_flags_headings_within_half_a_turn_of_an_answer_edge():
    """q1's edges at +-7.5 and +-172.5 degrees, net_turn's at +-7.5; the lattice's own headings
    (multiples of 15) lie half a turn from each edge, so none of them is near one."""
    from bitnav.queries import near_heading_edge

    def poses(deg):  # a start pose, then one turned by deg (any frame)
        return np.array([[1.0, 2.0, 0.3], [1.0, 2.0, 0.3 + np.radians(deg)]])

    for deg, q1, net in [(0, False, False), (4, True, True), (11, True, True), (-6, True, True), (15, False, False),
                         (170, True, False), (-176, True, False), (180, False, False), (90, False, False),
                         (-3.9, True, True)]:
        assert near_heading_edge("q1", poses(deg)) is q1, deg
        assert near_heading_edge("net_turn", poses(deg)) is net, deg
    with pytest.raises(InputError, match="no heading edges"):
        near_heading_edge("distance", poses(0))
