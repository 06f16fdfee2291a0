import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from reference import naive_retrieval_metrics

import bitnav
from bitnav.cli.main import main
from bitnav.evaluation.retrieval import retrieval_metrics
from bitnav.models import EncoderConfig, TrajectoryEncoder

TINY = EncoderConfig(hidden_size=16, head_hidden=16, embed_dim=8)


def _clustered(rng, groups=40, size=10, dim=12, noise=1.0):
    y = np.repeat(np.arange(groups), size)
    x = rng.normal(size=(groups, dim))[y] + noise * rng.normal(size=(len(y), dim))
    return x / np.linalg.norm(x, axis=1, keepdims=True), y


@pytest.mark.parametrize("chunk", [7, 64, 4096])
def test_chunked_metrics_equal_the_naive_loop(chunk):
    rng = np.random.default_rng(chunk)
    x, y = _clustered(rng)
    y = np.concatenate([y, [999]])  # a singleton group: no positives, left out of the mean
    x = np.vstack([x, -x[:1]])  # a distinct direction: no exact similarity ties
    fast, slow = retrieval_metrics(x, y, chunk=chunk), naive_retrieval_metrics(x, y)
    for k, v in slow.items():
        assert abs(fast[k] - v) < 1e-6, k
    assert fast["queries"] == len(y) - 1
    fe, se = retrieval_metrics(x, y, metric="euclidean", chunk=chunk), naive_retrieval_metrics(x, y, metric="euclidean")
    for k, v in se.items():
        assert abs(fe[k] - v) < 1e-6, k


def test_metrics_agree_with_pytorch_metric_learning():
    from pytorch_metric_learning.distances import CosineSimilarity
    from pytorch_metric_learning.utils.accuracy_calculator import AccuracyCalculator
    from pytorch_metric_learning.utils.inference import CustomKNN

    x, y = _clustered(np.random.default_rng(0), noise=1.5)
    ours = retrieval_metrics(x, y)
    calc = AccuracyCalculator(include=("precision_at_1", "mean_average_precision_at_r", "r_precision"),
                              knn_func=CustomKNN(CosineSimilarity()))
    ref = calc.get_accuracy(torch.tensor(x, dtype=torch.float32), torch.tensor(y), ref_includes_query=True)
    assert abs(ours["precision@1"] - ref["precision_at_1"]) < 1e-6
    assert abs(ours["map@r"] - ref["mean_average_precision_at_r"]) < 1e-6
    assert abs(ours["recall@9"] - ref["r_precision"]) < 1e-6  # R = 9 positives: R-precision


def test_paper_recall_is_bounded_by_k_over_9():
    x, y = _clustered(np.random.default_rng(1), noise=0.01)
    m = retrieval_metrics(x, y)
    assert m["recall@1"] == pytest.approx(1.0) and m["recall@1_paper"] == pytest.approx(1 / 9)
    assert m["recall@5_paper"] == pytest.approx(5 / 9) and m["recall@9_paper"] == pytest.approx(1.0)


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("enc")
    torch.manual_seed(0)
    TrajectoryEncoder(TINY).save_pretrained(d / "enc")
    main(["data", "build", "--procedural", "20", "--out", str(d / "g.parquet")])
    return d


def test_eval_retrieval_cli(encoder_dir, tmp_path):
    out = tmp_path / "r.json"
    res = main(["eval", "retrieval", "--checkpoint", str(encoder_dir / "enc"), "--data",
                str(encoder_dir / "g.parquet"), "--json", str(out)])
    on_disk = json.loads(out.read_text())
    for k in ("recall@1", "recall@5", "recall@9", "recall@1_paper", "recall@9_paper", "hit@5", "map@r",
              "precision@1", "infonce"):
        assert k in on_disk
    assert on_disk["end_pose_baseline"]["recall@9"] > 0.9  # groups share their end pose
    assert res["pool"] == 200


def test_embed_cli_and_python_call_agree(encoder_dir, tmp_path):
    jl = tmp_path / "t.jsonl"
    trajs = [[1, 1, 2, "forward", 0], [3, 3, 1], ["turn-left", 1, 1, 1, 1, 1]]
    jl.write_text("\n".join(json.dumps({"actions": a}) for a in trajs) + "\n")
    main(["embed", "--checkpoint", str(encoder_dir / "enc"), "--trajectories", str(jl), "--out", str(tmp_path / "e.npy")])
    e = np.load(tmp_path / "e.npy")
    assert e.shape == (3, 8) and np.allclose(np.linalg.norm(e, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(bitnav.embed(encoder_dir / "enc", jl), e, atol=1e-6)
    single = bitnav.embed(encoder_dir / "enc", [trajs[1]])
    np.testing.assert_allclose(single[0], e[1], atol=1e-5)  # input order kept, batch-independent
    g = bitnav.embed(encoder_dir / "enc", encoder_dir / "g.parquet")
    assert g.shape == (200, 8)


def test_probe_cli_runs(encoder_dir):
    r = main(["eval", "probe", "--checkpoint", str(encoder_dir / "enc"), "--n-train", "300"])
    assert 0 <= r["z"]["q1"] <= 1 and 0 <= r["pooled"]["q2"] <= 1 and r["n_test"] == 1050


class _Oracle:
    """An 'encoder' whose z is the one-hot Q1 answer and whose pooled vector is noise."""

    def embed_actions(self, trajs, output="z"):
        from bitnav.queries import QUERIES, answers

        if output == "pooled":
            return np.random.default_rng(len(trajs)).normal(size=(len(trajs), 16)).astype(np.float32)
        names = answers("q1", trajs)[0]
        return np.eye(4, dtype=np.float32)[[QUERIES["q1"].choices.index(n) for n in names]]


def test_probe_reads_what_the_embedding_holds_and_nothing_more():
    from bitnav.evaluation.probes import linear_probe

    r = linear_probe(_Oracle(), queries=("q1",), n_train=600)
    assert r["z"]["q1"] == 1.0  # the answer is linearly in z
    assert abs(r["pooled"]["q1"] - r["majority"]["q1"]) < 0.06  # noise reads no better than the majority class


def test_probe_per_class_counts_the_canonical_answers():
    """Per-class accuracy: the oracle's z is right on every class; the noise probe's per-class
    figures, weighted by their counts, give back its overall accuracy; balanced is their mean."""
    from bitnav.data.procedural import evaluation_trajectories
    from bitnav.evaluation.probes import linear_probe
    from bitnav.queries import answers

    r = linear_probe(_Oracle(), queries=("q1",), n_train=600, class_weight="balanced")
    truth = answers("q1", evaluation_trajectories())[0]
    per_z, per_p = r["per_class"]["z"]["q1"], r["per_class"]["pooled"]["q1"]
    assert {a: v["n"] for a, v in per_z.items()} == {a: truth.count(a) for a in set(truth)}
    assert all(v["accuracy"] == 1.0 for v in per_z.values()) and r["balanced"]["z"]["q1"] == 1.0
    n = sum(v["n"] for v in per_p.values())
    assert abs(sum(v["accuracy"] * v["n"] for v in per_p.values()) / n - r["pooled"]["q1"]) < 1e-9
    assert abs(r["balanced"]["pooled"]["q1"] - np.mean([v["accuracy"] for v in per_p.values()])) < 1e-12


def test_eval_bad_inputs(encoder_dir, tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"actions": [1, 2]}\n{"actions": [1, 7]}\n')
    import pyarrow as pa
    import pyarrow.parquet as pq
    pq.write_table(pa.table({"x": [1]}), tmp_path / "nocols.parquet")
    cases = [
        (["embed", "--checkpoint", str(encoder_dir / "enc"), "--trajectories", str(bad), "--out", str(tmp_path / "o.npy")],
         "bad.jsonl:2"),
        (["eval", "retrieval", "--checkpoint", str(encoder_dir / "enc"), "--data", str(tmp_path / "nocols.parquet")],
         "missing required column"),
        (["eval", "retrieval", "--checkpoint", str(tmp_path / "none"), "--data", str(encoder_dir / "g.parquet")],
         "checkpoint not found"),
    ]
    for args, msg in cases:
        r = subprocess.run([sys.executable, "-m", "bitnav", *args], capture_output=True, text=True)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o.npy").exists()


def test_ablation_grid_tiny(tmp_path, encoder_dir):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("encoder: {hidden_size: 8, head_hidden: 8, embed_dim: 8, d_model: 8, nhead: 2, dim_feedforward: 16}\n")
    r = main(["ablate", "--data", str(encoder_dir / "g.parquet"), "--val", str(encoder_dir / "g.parquet"),
              "--out", str(tmp_path / "abl"), "--steps", "2", "--val-max-groups", "8", "--config", str(cfg),
              "--no-progress"])
    assert len(r["cells"]) == 16
    for f in ("ablation.json", "ablation.md", "arch_loss.png", "feature_recall.png"):
        assert (tmp_path / "abl" / f).exists()


def test_the_converged_grid_keeps_seeds_curves_and_a_report(tmp_path, encoder_dir, vlnce_small):
    """Seeds in their own folders, cross-source figures at every validation, patience, and a
    report drawn from the folder alone (ablation.md over seeds, curves.png)."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("encoder: {hidden_size: 8, head_hidden: 8, embed_dim: 8}\npatience: 1\n"
                   f"val_cross_source: [greedy, threshold-10]\nvlnce: {vlnce_small}\n")
    grid = tmp_path / "grid"
    args = ["ablate", "--data", str(encoder_dir / "g.parquet"), "--val", str(encoder_dir / "g.parquet"),
            "--out", str(grid), "--steps", "12", "--val-max-groups", "0", "--config", str(cfg), "--features", "7d",
            "--archs", "gru", "lstm", "--seeds", "0", "1", "--no-progress"]
    r = main(args)
    assert sorted(c["cell"] for c in r["cells"]) == ["gru_7d_s0", "gru_7d_s1", "lstm_7d_s0", "lstm_7d_s1"]
    for c in r["cells"]:
        assert 0 <= c["cross_source/min"] <= min(c["cross_source/greedy"], c["cross_source/threshold-10"])
        assert c["timesteps_per_second"] > 0 and c["parameters"] > 0
    gru = next(row for row in r["summary"] if row["arch"] == "gru")
    assert gru["seeds"] == [0, 1] and gru["recall@9"]["sd"] is not None
    for f in ("ablation.json", "ablation.md", "arch_loss.png", "feature_recall.png", "curves.png"):
        (grid / f).unlink()
    again = main(["ablate", "--report", "--out", str(grid)])
    assert again["cells"] == r["cells"] and "Over seeds" in (grid / "ablation.md").read_text()
    assert (grid / "curves.png").exists()
    costed = main(["ablate", "--report", "--costs", "--out", str(grid)])["costs"]
    assert set(costed["encoders"]) == {"gru", "lstm"} and costed["ts"] == [10, 124, 1000]
    for arch, row in costed["encoders"].items():  # the memory's own count is the training run's
        assert row["parameters"] == next(c["parameters"] for c in r["cells"] if c["arch"] == arch)
        assert set(row) >= {"incremental_ms", "exact_ms", "reencode_ms"} and "window_ms" not in row
        assert all(v > 0 for d in (row["incremental_ms"], row["exact_ms"], row["reencode_ms"]) for v in d.values())
    assert "Cost per architecture" in (grid / "ablation.md").read_text()
