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
