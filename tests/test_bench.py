"""The benchmarks run (at a tiny size); they are never timed here."""

from lm_helpers import tiny_llama

from bitnav.cli.main import main


def test_bench_quick_runs_and_reports_ratios(tmp_path):
    lm = tiny_llama()
    lm.model.save_pretrained(tmp_path / "lm")
    lm.tokenizer.save_pretrained(tmp_path / "lm")
    r = main(["bench", "--quick", "--json", str(tmp_path / "b.json"), "--lm", "hf:" + str(tmp_path / "lm")])
    assert (tmp_path / "b.json").exists()
    assert set(r["training"]["speedup_vs_naive"]) >= {"naive_fp32", "ours_fp32", "ours_bf16"}
    assert r["streaming"]["incremental_gru_ms"] and r["streaming"]["exact_bigru_ms"]
    assert r["streaming"]["incremental_gru_fp16_ms"] and 0 < r["streaming"]["fp16_max_abs_z_diff"]["incremental_gru"] < 1e-2
    assert r["prompt"]["tokens_qwen3"]["text_history"] > r["prompt"]["tokens_qwen3"]["bite"]
    assert r["retrieval"]["chunked"]["recall@9"] == r["retrieval"]["full_matrix"]["recall@9"]
    assert r["data"]["trajectories"] == 500


def test_interleaved_times_keeps_every_round_but_the_warm_up_and_alternates_the_cells():
    from bitnav.bench.common import interleaved_times

    calls = []
    times, last = interleaved_times(["a", "b"], lambda c: calls.append(c) or len(calls), repeats=3)
    assert calls == ["a", "b"] * 4  # one warm-up round, then three, cell after cell
    assert {c: len(t) for c, t in times.items()} == {"a": 3, "b": 3}
    assert last == {"a": 7, "b": 8} and all(t >= 0 for v in times.values() for t in v)


def test_memory_costs_time_the_windowed_exact_mode_where_no_o1_memory_exists():
    import torch

    from bitnav.bench.streaming import memory_costs
    from bitnav.models import EncoderConfig, TrajectoryEncoder

    torch.manual_seed(0)
    small = dict(hidden_size=8, head_hidden=8, embed_dim=8, d_model=8, nhead=2, dim_feedforward=16)
    encs = {a: TrajectoryEncoder(EncoderConfig(arch=a, **small)) for a in ("transformer", "bigru", "gru")}
    r = memory_costs(encs, ts=(5, 30), window=8, repeats=2)
    for name, enc in encs.items():
        row = r["encoders"][name]
        assert row["parameters"] == sum(p.numel() for p in enc.parameters())
        fast = "incremental_ms" if name == "gru" else "window_ms"
        assert set(row[fast]) == set(row["exact_ms"]) == set(row["reencode_ms"]) == {5, 30}
        assert ("window_ms" in row) == (name != "gru")
    assert r["window"] == 8 and r["threads"] == 1
