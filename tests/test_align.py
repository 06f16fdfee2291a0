import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import free_port
from lm_helpers import tiny_llama

from bitnav.cli.main import main
from bitnav.errors import InputError
from bitnav.evaluation.qa import length_bin, parse_answer, score
from bitnav.models import EncoderConfig, TrajectoryEncoder


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    d = tmp_path_factory.mktemp("align")
    torch.manual_seed(0)
    TrajectoryEncoder(EncoderConfig(hidden_size=16, head_hidden=16, embed_dim=8)).save_pretrained(d / "enc")
    lm = tiny_llama(hidden=32)
    lm.model.save_pretrained(d / "lm")
    lm.tokenizer.save_pretrained(d / "lm")
    main(["data", "build", "--procedural", "6", "--out", str(d / "g.parquet")])
    rng = np.random.default_rng(0)
    (d / "t.jsonl").write_text("".join(json.dumps({"actions": rng.integers(1, 4, size=n).tolist()}) + "\n"
                                       for n in (20, 40, 60, 80, 110, 30)))
    return d


def _align_args(parts, out, *extra, batch="4"):
    return ["align", "--checkpoint", str(parts / "enc"), "--lm", "hf:" + str(parts / "lm"), "--out", str(out),
            "--steps", "4", "--batch-size", batch, "--random-trajectories", "40", "--val-trajectories", "6",
            "--val-every", "2", "--checkpoint-every", "2", "--train-groups", str(parts / "g.parquet"),
            "--queries", "q1", "q2", "net_turn", "--no-progress", "--threads", "1", *extra]


def test_align_then_eval_qa(parts, tmp_path):
    s = main(_align_args(parts, tmp_path / "run"))
    assert s["global_step"] == 4 and {"q1", "q2", "net_turn", "mean", "balanced_mean", "q1_balanced"} <= set(s["best"])
    for f in ("config.json", "metrics.jsonl", "results.json", "best/projector.safetensors",
              "best/projector_config.json", "checkpoints/latest.json"):
        assert (tmp_path / "run" / f).exists(), f
    resumed = main(["align", "--resume", str(tmp_path / "run"), "--steps", "6", "--no-progress"])
    assert resumed["global_step"] == 6
    summ = main(_align_args(parts, tmp_path / "summary", "--projector-input", "summary", "--steps", "2"))
    assert summ["global_step"] == 2 and summ["best_step"] == 2
    # tools/ship_projector.py --step: the projector half of a checkpoint is the projector best/ saved at that step
    sys.path.insert(0, str(Path(__file__).parents[1] / "tools"))
    try:
        from ship_projector import export_step
    finally:
        sys.path.pop(0)
    from safetensors.torch import load_file

    exported = export_step(tmp_path / "summary", 2)
    best = load_file(str(tmp_path / "summary" / "best" / "projector.safetensors"))
    got = load_file(str(exported / "projector.safetensors"))
    assert set(got) == set(best) and all(torch.equal(got[k], best[k]) for k in best)
    assert json.loads((exported / "projector_config.json").read_text())["step"] == 2
    out = tmp_path / "qa" / "qa.json"
    r = main(["eval", "qa", "--checkpoint", str(parts / "enc"), "--projector", str(tmp_path / "run"),
              "--summary-projector", str(tmp_path / "summary"),
              "--lm", "hf:" + str(parts / "lm"), "--json", str(out), "--trajectories", str(parts / "t.jsonl"),
              "--no-progress"])
    on_disk = json.loads(out.read_text())
    for setup in ("bite", "summary", "no_history", "text_history"):
        for q in ("q1", "q2", "home_direction", "revisit"):
            res = on_disk["accuracy"][setup][q]
            assert "overall" in res and "balanced" in res
            m = np.array(res["confusion"]["matrix"])
            assert m.sum() == 6 and sum(v["n"] for v in res["per_class"].values()) == 6
    tok = on_disk["tokens"]["qwen3"]
    assert max(tok["bite"]) - min(tok["bite"]) <= 4  # constant but for the [Action N] line (digits, action name)
    assert tok["text_history"][-1] > 5 * tok["bite"][-1]
    for f in ("qa_table.md", "qa_classes.md", "qa_means.md", "qa_tokens.png", "qa_accuracy_q1.png",
              "qa_accuracy_q2.png"):
        assert (tmp_path / "qa" / f).exists()
    assert not list((tmp_path / "qa").glob("*.partial.jsonl"))  # the text-history journal goes with the result
    assert r["trajectories"] == 6
    # the report redraws from the JSON alone; the text-history subset keeps its own indices
    (tmp_path / "qa" / "qa_table.md").unlink()
    main(["eval", "qa-report", str(out)])
    table = (tmp_path / "qa" / "qa_table.md").read_text()
    assert table.startswith("| Steps |")
    # setups asked in separate runs merge back into the one table
    halves = []
    for i, keep in enumerate((("bite", "summary"), ("no_history", "text_history"))):
        part = {k: ({s: v[s] for s in keep} if k in ("precision", "answered", "accuracy", "per_item") else v)
                for k, v in on_disk.items()}
        halves.append(tmp_path / f"half{i}.json")
        halves[-1].write_text(json.dumps(part))
    main(["eval", "qa-report", *map(str, halves), "--out", str(tmp_path / "merged" / "qa.json")])
    merged = json.loads((tmp_path / "merged" / "qa.json").read_text())
    assert merged["accuracy"] == on_disk["accuracy"] and merged["per_item"] == on_disk["per_item"]
    assert (tmp_path / "merged" / "qa_table.md").read_text() == table
    from bitnav.errors import InputError
    from bitnav.evaluation.qa_report import merge_qa_results

    with pytest.raises(InputError, match="more than one"):
        merge_qa_results([on_disk, on_disk])
    # --replace: a newer run of one setup listed first updates the merged table, the rest stay
    newer = {k: ({"bite": v["bite"]} if k in ("precision", "answered", "accuracy", "per_item") else v)
             for k, v in on_disk.items()}
    newer["accuracy"] = {"bite": {q: dict(a, newer=True) for q, a in on_disk["accuracy"]["bite"].items()}}
    newer["config"] = dict(on_disk["config"], setups=["bite"], json="newer.json")
    (tmp_path / "newer.json").write_text(json.dumps(newer))
    main(["eval", "qa-report", str(tmp_path / "newer.json"), str(tmp_path / "merged" / "qa.json"), "--replace",
          "--out", str(tmp_path / "updated" / "qa.json")])
    updated = json.loads((tmp_path / "updated" / "qa.json").read_text())
    assert updated["accuracy"]["bite"] == newer["accuracy"]["bite"]
    assert {s: updated["accuracy"][s] for s in ("no_history", "summary", "text_history")} == \
        {s: on_disk["accuracy"][s] for s in ("no_history", "summary", "text_history")}
    assert list(updated["accuracy"]) == list(merged["accuracy"])  # the table keeps its row order
    gave = [(c.get("json"), c["setups"]) for c in updated["merged_from"]]
    assert gave[0] == ("newer.json", ["bite"])  # each run's config with the setups it still gives
    assert sorted(s for _, ss in gave[1:] for s in ss) == ["no_history", "summary", "text_history"]
    other = dict(json.loads(halves[1].read_text()), lengths=on_disk["lengths"] + [1])
    with pytest.raises(InputError, match="lengths"):
        merge_qa_results([json.loads(halves[0].read_text()), other])
    sub = main(["eval", "qa", "--checkpoint", str(parts / "enc"), "--projector", str(tmp_path / "run"),
                "--lm", "hf:" + str(parts / "lm"), "--json", str(tmp_path / "qa2" / "qa.json"), "--trajectories",
                str(parts / "t.jsonl"), "--history-per-length", "1", "--queries", "q1", "--no-progress",
                "--setups", "bite", "no_history", "text_history"])
    lengths = [len(a) for a in sub["lengths"]] if isinstance(sub["lengths"][0], list) else sub["lengths"]
    idx = sub["per_item"]["text_history"]["index"]
    assert sub["answered"]["bite"] == 6 and len(idx) == len(set(lengths)) == sub["answered"]["text_history"]
    assert sorted({lengths[i] for i in idx}) == sorted(set(lengths))


def test_real_path_protocol_asks_along_each_path(parts, tmp_path, vlnce_root):
    from bitnav.evaluation.qa_run import real_path_prefixes

    prefixes, meta = real_path_prefixes(vlnce_root, "val_unseen", every=20, max_paths=3)
    assert len({m["path"] for m in meta}) == 3
    for p, m in zip(prefixes, meta):
        assert len(p) == m["step"] and (m["step"] % 20 == 0 or m["step"] == m["length"]) and 0 not in p
    r = main(["eval", "qa", "--checkpoint", str(parts / "enc"), "--projector", str(_projector(parts, tmp_path)),
              "--lm", "hf:" + str(parts / "lm"), "--json", str(tmp_path / "r2r" / "qa.json"), "--protocol", "r2r",
              "--vlnce", str(vlnce_root), "--every", "20", "--max-paths", "3", "--queries", "q1", "home_direction",
              "--setups", "bite", "no_history", "--no-progress"])
    assert r["trajectories"] == len(prefixes) and r["bins"][0] == [1, 35]
    from bitnav.evaluation.qa_run import errors_by, result_trajectories

    saved = json.loads((tmp_path / "r2r" / "qa.json").read_text())
    rebuilt = result_trajectories(saved)
    assert len(rebuilt) == len(prefixes) and all(np.array_equal(a, b) for a, b in zip(rebuilt, prefixes))
    by_length = errors_by(saved, "q1", lambda a: "long" if len(a) > 20 else None)
    assert set(by_length) == {"bite", "no_history"}
    for setup, (n, wrong) in by_length.items():  # against a loop over the saved items
        items = saved["per_item"][setup]
        long = [ok for i, ok in zip(items["index"], items["q1"]) if len(prefixes[i]) > 20]
        assert (n["long"], wrong["long"]) == (len(long), long.count(False)) and set(n) <= {"long"}


def _projector(parts, tmp_path):
    main(_align_args(parts, tmp_path / "p", "--steps", "1", "--val-trajectories", "0"))
    return tmp_path / "p"


def test_qa_report_rejects_a_file_that_is_not_a_result(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text('{"accuracy": 3}')
    r = subprocess.run([sys.executable, "-m", "bitnav", "eval", "qa-report", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "x.json" in r.stderr and "Traceback" not in r.stderr, r.stderr


def _projector_weights(run, step):
    from safetensors.torch import load_file

    return load_file(str(run / "checkpoints" / f"step-{step:07d}" / "model.safetensors"))


def _max_diff(a, b):
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


@pytest.mark.parametrize("aux_weight", [0.0, 0.5])
def test_resumed_alignment_reaches_the_uninterrupted_weights(parts, tmp_path, aux_weight):
    """Also with the auxiliary answer heads, whose weights and moments live in the checkpoints."""
    from bitnav.training.align import AlignConfig, align

    kw = dict(checkpoint=str(parts / "enc"), lm="hf:" + str(parts / "lm"), steps=4, batch_size=4,
              random_trajectories=40, val_trajectories=0, checkpoint_every=2, train_groups=str(parts / "g.parquet"),
              queries=("q1", "q2"), progress=False, threads=1, bf16=False, aux_weight=aux_weight, aux_batch=16,
              aux_heading=aux_weight > 0, log_every=1)
    align(AlignConfig(out=str(tmp_path / "a"), **kw))
    align(AlignConfig(out=str(tmp_path / "b"), **kw))  # then pretend it died after step 2
    (tmp_path / "b" / "checkpoints" / "latest.json").write_text('{"step": 2, "path": "step-0000002"}')
    align(AlignConfig(out=str(tmp_path / "b"), **kw), resume=True)
    a, b = _projector_weights(tmp_path / "a", 4), _projector_weights(tmp_path / "b", 4)
    assert _max_diff(a, b) == 0.0
    assert _max_diff(a, _projector_weights(tmp_path / "a", 2)) > 0  # it did learn between the two
    rows = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert all(("aux_loss" in r) == (aux_weight > 0) for r in rows if r["split"] == "train")
    from safetensors.torch import load_file

    best = load_file(str(tmp_path / "a" / "best" / "projector.safetensors"))
    assert not any("answer_heads" in k for k in best)  # the heads are for training only
    last = {k.removeprefix("projector."): v for k, v in a.items() if not k.startswith("answer_heads.")}
    assert set(best) == set(last) and _max_diff(best, last) == 0.0
    assert any(k.startswith("answer_heads.") for k in a) == (aux_weight > 0)


def test_align_under_torchrun_two_processes_equals_one_process(parts, tmp_path):
    """2 ranks x 4 examples == 1 process x 8 examples: every answer token of the global batch weighs the same."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    args = lambda out, bs: _align_args(parts, out, "--fp32", batch=bs)  # noqa: E731
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                        free_port(), "-m", "bitnav", *args(tmp_path / "ddp", "4")], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    one = subprocess.run([sys.executable, "-m", "bitnav", *args(tmp_path / "one", "8")], capture_output=True,
                         text=True, env=env)
    assert one.returncode == 0, one.stderr[-3000:]
    assert json.loads((tmp_path / "ddp" / "results.json").read_text())["global_step"] == 4
    two_w, one_w = _projector_weights(tmp_path / "ddp", 4), _projector_weights(tmp_path / "one", 4)
    assert _max_diff(two_w, one_w) < 1e-5
    assert _max_diff(one_w, _projector_weights(tmp_path / "one", 2)) > 1e-4


def test_shared_prefix_replies_equal_separate_generation(parts):
    from bitnav.evaluation.qa import ask, ask_shared_prefix
    from bitnav.training.align import AlignConfig, build_model

    tlm = build_model(AlignConfig(checkpoint=str(parts / "enc"), lm="hf:" + str(parts / "lm")))
    rng = np.random.default_rng(3)
    trajs = [rng.integers(1, 4, size=n) for n in (21, 37)]
    shared = ask_shared_prefix(tlm, trajs, ["q1", "q2", "last_turn"], "text_history", progress=False)
    for q in ("q1", "q2", "last_turn"):
        assert shared[q] == ask(tlm, trajs, q, "text_history", batch_size=1, progress=False)


def test_an_interrupted_text_history_run_goes_on_from_its_journal(parts, tmp_path, monkeypatch):
    from bitnav.evaluation.qa import ReplyJournal, ask_shared_prefix
    from bitnav.training.align import AlignConfig, build_model

    tlm = build_model(AlignConfig(checkpoint=str(parts / "enc"), lm="hf:" + str(parts / "lm")))
    rng = np.random.default_rng(4)
    trajs = [rng.integers(1, 4, size=n) for n in (21, 26, 33)]
    queries = ["q1", "last_turn"]
    whole = ask_shared_prefix(tlm, trajs, queries, "text_history", max_new_tokens=6, progress=False)
    model = tlm.lm.model
    generate, calls = model.generate, []

    def failing_second(*a, **k):  # the run is killed while it decodes the second trajectory
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return generate(*a, **k)

    journal = ReplyJournal(tmp_path / "qa.json.partial.jsonl", {"lm": "tiny"})
    monkeypatch.setattr(model, "generate", failing_second)
    with pytest.raises(KeyboardInterrupt):
        ask_shared_prefix(tlm, trajs, queries, "text_history", max_new_tokens=6, progress=False, journal=journal)
    assert list(journal.load()) == [0]
    with open(journal.path, "a") as f:
        f.write('{"index": 1, "repl')  # a line cut short by the kill
    calls.clear()
    monkeypatch.setattr(model, "generate", lambda *a, **k: calls.append(1) or generate(*a, **k))
    again = ask_shared_prefix(tlm, trajs, queries, "text_history", max_new_tokens=6, progress=False, journal=journal)
    assert again == whole and len(calls) == 2  # the first trajectory's replies were not decoded again
    assert ReplyJournal(journal.path, {"lm": "another"}).load() == {}  # another run's journal is not reused


def test_no_history_decodes_each_distinct_prompt_once_with_the_same_replies(parts, monkeypatch):
    from bitnav.bridge.prompts import user_text
    from bitnav.evaluation.qa import ask
    from bitnav.queries import get_query
    from bitnav.training.align import AlignConfig, build_model

    tlm = build_model(AlignConfig(checkpoint=str(parts / "enc"), lm="hf:" + str(parts / "lm")))
    rng = np.random.default_rng(5)
    trajs = [np.r_[rng.integers(1, 4, size=n - 1), last] for n, last in
             ((21, 1), (21, 1), (30, 2), (21, 1), (30, 2), (21, 3))]  # 3 distinct last lines
    question = get_query("q1").question
    alone = [tlm.generate([tlm.format_prompt(user_text("no_history", question, actions=t))], max_new_tokens=6)[0]
             for t in trajs]
    calls = []
    generate = tlm.generate
    monkeypatch.setattr(tlm, "generate", lambda prompts, *a, **k: calls.append(len(prompts)) or generate(prompts, *a, **k))
    assert ask(tlm, trajs, "q1", "no_history", batch_size=2, max_new_tokens=6, progress=False) == alone
    assert sum(calls) == 3
    calls.clear()
    ask(tlm, trajs, "q1", "bite", batch_size=2, max_new_tokens=6, progress=False)
    assert sum(calls) == len(trajs)  # the token differs per trajectory: no sharing


def test_sampler_draws_queries_by_weight_and_classes_by_frequency_power():
    from bitnav.training.align import BalancedQuerySampler

    targets = {"q1": ["a"] * 900 + ["b"] * 100, "q2": ["c"] * 500 + ["d"] * 500}
    rng = np.random.default_rng(0)
    for balance, p_a in ((1.0, 0.9), (0.5, 0.75), (0.0, 0.5)):
        qs, idx = BalancedQuerySampler(targets, balance).draw(rng, 20000)
        q1 = np.array(qs) == "q1"
        assert abs(q1.mean() - 0.5) < 0.015
        assert abs(np.mean([targets["q1"][i] == "a" for i in idx[q1]]) - p_a) < 0.015
    qs, _ = BalancedQuerySampler(targets, 0.5, {"q1": 3.0}).draw(rng, 20000)
    assert abs(np.mean(np.array(qs) == "q1") - 0.75) < 0.015
    qs, _ = BalancedQuerySampler(targets, 0.5, {"q2": 0.0}).draw(rng, 2000)
    assert set(qs) == {"q1"}


def test_sampler_draws_boundary_members_more_often_within_their_class():
    from bitnav.training.align import BalancedQuerySampler

    targets = {"q1": ["a"] * 900 + ["b"] * 100, "q2": ["c"] * 1000}
    boundary = {"q1": np.arange(1000) % 10 == 0}  # 90 of class a, 10 of class b
    sampler = BalancedQuerySampler(targets, 0.5, None, boundary, {"q1": 4.0})
    qs, idx = sampler.draw(np.random.default_rng(1), 40000)
    i1 = idx[np.array(qs) == "q1"]
    a, b = i1[i1 < 900], i1[i1 >= 900]
    assert abs(len(a) / len(i1) - 0.75) < 0.015  # the class shares of balance 0.5 stay
    share = 4 * 90 / (4 * 90 + 810)  # boundary members of a drawn 4x as often as the others
    assert abs(boundary["q1"][a].mean() - share) < 0.02
    assert abs(boundary["q1"][b].mean() - 4 * 10 / (4 * 10 + 90)) < 0.04
    assert len(np.unique(a)) > 850  # every member can still be drawn


def test_source_classes_draw_an_answer_of_each_source_in_its_own_share():
    from bitnav.training.align import AlignConfig, BalancedQuerySampler, draw_classes

    # 1,000 random trajectories (350 answer f, 650 answer l), then 9,000 R2R ones, all f
    targets = {"q2": ["f"] * 350 + ["l"] * 650 + ["f"] * 9000, "q1": ["a"] * 10000}
    classes = draw_classes(targets, ["q2"], 1000)
    assert classes["q1"] is targets["q1"]
    assert classes["q2"][0] == "random|f" and classes["q2"][400] == "random|l" and classes["q2"][-1] == "r2r|f"

    def random_f_per_random_l(by):
        qs, idx = BalancedQuerySampler(by, 0.5, {"q1": 0.0}).draw(np.random.default_rng(2), 40000)
        return np.sum(idx < 350) / np.sum((idx >= 350) & (idx < 1000))

    # pooled by answer, f is one class of 9,350, so a random f is drawn sqrt(9350)*350/9350 : sqrt(650)
    plain = np.sqrt(9350) * 350 / 9350 / np.sqrt(650)
    assert abs(random_f_per_random_l(targets) - plain) < 0.02  # 0.14: close random f cases are rarely seen
    assert abs(random_f_per_random_l(classes) - np.sqrt(350) / np.sqrt(650)) < 0.05  # 0.73 with the split
    with pytest.raises(InputError, match="source_classes names 'q3'"):
        AlignConfig(queries=("q1", "q2"), source_classes=("q3",))


def test_align_init_from_starts_at_the_given_projector(parts, tmp_path):
    from safetensors.torch import load_file

    first = _projector(parts, tmp_path)
    main(_align_args(parts, tmp_path / "init", "--init-from", str(first), "--steps", "1", "--lr", "1e-12",
                     "--warmup-steps", "0", "--val-trajectories", "0", "--query-weights", "q1=2", "net_turn=0",
                     "--boundary-weights", "q1=3"))
    a, b = (load_file(str(d / "best" / "projector.safetensors")) for d in (first, tmp_path / "init"))
    assert _max_diff(a, b) < 1e-6  # mu, sigma and the weights all come from --init-from
    stored = json.loads((tmp_path / "init" / "config.json").read_text())["align"]
    assert stored["init_from"] == str(first) and stored["query_weights"] == {"q1": 2.0, "net_turn": 0.0}
    assert stored["boundary_weights"] == {"q1": 3.0}
    summary = _align_args(parts, tmp_path / "bad", "--init-from", str(first), "--projector-input", "summary")
    r = subprocess.run([sys.executable, "-m", "bitnav", *summary], capture_output=True, text=True)
    assert r.returncode == 2 and "pooled projector" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "bitnav", *_align_args(parts, tmp_path / "bad2", "--query-weights", "q9=1")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "q9=1" in r.stderr
    r = subprocess.run([sys.executable, "-m", "bitnav", *_align_args(parts, tmp_path / "bad3", "--boundary-weights", "q1=0")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "boundary_weights must be finite and > 0" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "bitnav", *_align_args(parts, tmp_path / "bad4", "--aux-heading")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "aux_heading needs aux_weight > 0" in r.stderr, r.stderr


def test_align_init_from_a_projector_of_another_encoder_realigns_it(parts, tmp_path):
    """A projector aligned to one encoder starts a run on a fine-tune of it: the weights come
    from --init-from, mu and sigma are recomputed on the new encoder's outputs, and the result
    is paired with the new encoder (and refused with the old one)."""
    from safetensors.torch import load_file

    from bitnav.bridge.pairing import check_projector_encoder
    from bitnav.bridge.projector import TrajectoryProjector

    first = _projector(parts, tmp_path)
    enc = TrajectoryEncoder.from_pretrained(parts / "enc")
    with torch.no_grad():
        for p in enc.parameters():
            p.mul_(1.5)  # another encoder of the same shape
    enc.save_pretrained(tmp_path / "enc2")
    args = _align_args(parts, tmp_path / "re", "--init-from", str(first), "--steps", "1", "--lr", "1e-12",
                       "--warmup-steps", "0", "--val-trajectories", "0")
    args[args.index("--checkpoint") + 1] = str(tmp_path / "enc2")
    main(args)
    a, b = (load_file(str(d / "best" / "projector.safetensors")) for d in (first, tmp_path / "re"))
    weights = [k for k in a if k.startswith("mlp.")]
    assert weights and _max_diff({k: a[k] for k in weights}, {k: b[k] for k in weights}) < 1e-6
    assert float((a["input_std"] - b["input_std"]).abs().max()) > 1e-3  # re-standardised on enc2
    moved = TrajectoryProjector.from_pretrained(tmp_path / "re")
    check_projector_encoder(tmp_path / "enc2", moved)
    with pytest.raises(InputError, match="different encoder"):
        check_projector_encoder(parts / "enc", moved)


def test_a_pooled_projector_widens_to_read_the_heading_slot_beside_h_bar(parts, tmp_path):
    """--projector-input pooled_slot from a pooled projector, on an encoder that is the old one
    plus a heading slot: the slot's columns of W_1 start at zero, so the first tokens are the
    old projector's; the result reads [h-bar; v / |v|] through the memory as in batch."""
    from bitnav.bridge.alignment import TrajectoryLM
    from bitnav.bridge.projector import TrajectoryProjector
    from bitnav.memory import TrajectoryMemory

    first = _projector(parts, tmp_path)
    old = TrajectoryEncoder.from_pretrained(parts / "enc")
    torch.manual_seed(1)
    enc = TrajectoryEncoder(EncoderConfig(hidden_size=16, head_hidden=16, embed_dim=8, heading_dims=24,
                                          slot_input="heading"))
    enc.load_state_dict({**enc.state_dict(), **old.state_dict()})
    enc.save_pretrained(tmp_path / "slot_enc")
    args = _align_args(parts, tmp_path / "wide", "--init-from", str(first), "--projector-input", "pooled_slot",
                       "--steps", "1", "--lr", "1e-12", "--warmup-steps", "0", "--val-trajectories", "0")
    args[args.index("--checkpoint") + 1] = str(tmp_path / "slot_enc")
    main(args)
    wide, narrow = TrajectoryProjector.from_pretrained(tmp_path / "wide"), TrajectoryProjector.from_pretrained(first)
    P = old.config.pooled_dim
    assert wide.config.input == "pooled_slot" and wide.config.in_dim == P + 24
    assert float(wide.mlp[0].weight[:, P:].detach().abs().max()) < 1e-6
    acts = [[1, 2, 1, 1, 3, 1], [3, 3, 1, 1, 1, 1, 1, 2]]
    x, lengths = enc.featurize(acts)
    with torch.no_grad():
        out = enc(x, lengths)
        torch.testing.assert_close(wide(out.pooled_slot), narrow(out.pooled), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out.pooled_slot[:, P:], enc.heading_slot(out.z))
    tlm = TrajectoryLM.from_pretrained(tmp_path / "wide" / "best", lm="hf:" + str(parts / "lm"))
    mem = TrajectoryMemory(tlm.encoder)
    for a in acts[1]:
        mem.step(a)
    torch.testing.assert_close(mem.embedding("pooled_slot"), out.pooled_slot[1], atol=1e-5, rtol=1e-5)
    with pytest.raises(InputError, match="pooled_slot needs an encoder with a heading slot"):
        old.config.output_dim("pooled_slot")


def test_parse_answer_and_scoring():
    assert parse_answer("q1", "The robot is facing to the left.") == "left"
    assert parse_answer("q1", "right, then left") == "right"
    assert parse_answer("q2", "Turn left appears most.") == "turn left"
    assert parse_answer("q2", "left") == "turn left"
    assert parse_answer("q1", "I cannot tell.") is None
    trajs = [np.array([1, 1, 2]), np.array([2, 3, 1])]  # the second ties on q2: every answer is right
    res = score("q2", trajs, ["forward", "turn right"])
    assert res["overall"] == 1.0 and res["tie_rate"] == 0.5
    assert length_bin(20) == "15-35" and length_bin(124) == "100-125" and length_bin(10) is None


def test_qa_bad_trajectory_line_is_reported(parts, tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"actions": [1, 1]}\nnot json\n')
    r = subprocess.run([sys.executable, "-m", "bitnav", "eval", "qa", "--checkpoint", str(parts / "enc"),
                        "--projector", str(tmp_path / "none"), "--json", str(tmp_path / "o.json"),
                        "--trajectories", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "bad.jsonl:2" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_qa_with_a_projector_for_another_encoder_is_refused_before_the_lm_loads(parts, tmp_path, monkeypatch):
    """The cheap digest check comes first: the language model is never loaded for a wrong pair."""
    import bitnav.evaluation.qa_run as qa_run
    from bitnav.errors import InputError

    proj = _projector(parts, tmp_path)
    torch.manual_seed(1)  # another encoder of the same shape: its weights, so its digest, differ
    TrajectoryEncoder(EncoderConfig(hidden_size=16, head_hidden=16, embed_dim=8)).save_pretrained(tmp_path / "other")

    def no_lm(*a, **k):
        raise AssertionError("the language model was loaded before the pair was checked")

    monkeypatch.setattr(qa_run, "load_language_model", no_lm)
    cfg = qa_run.QAConfig(checkpoint=str(tmp_path / "other"), projector=str(proj), lm="hf:" + str(parts / "lm"),
                          setups=("bite",), queries=("q1",), json=str(tmp_path / "qa" / "qa.json"), progress=False)
    with pytest.raises(InputError, match="trained on a different encoder checkpoint"):
        qa_run.run_qa(cfg)
    assert not (tmp_path / "qa").exists()


def test_query_means_average_the_queries_each_setup_asked():
    from bitnav.evaluation.qa_report import means_markdown, query_means

    acc = {"bite": {"q1": {"overall": 0.9, "balanced": 0.5}, "revisit": {"overall": 0.6, "balanced": 0.4},
                    "first_turn": {"overall": 0.3, "balanced": 0.2}},
           "no_history": {"q1": {"overall": 0.5, "balanced": 0.25}, "revisit": {"overall": 1.0, "balanced": 0.5},
                          "first_turn": {"overall": 0.5, "balanced": 0.5}}}
    m = query_means(acc)
    assert m["bite"]["all"] == pytest.approx({"queries": 3, "accuracy": 0.6, "balanced": 1.1 / 3})
    assert m["bite"]["path_shape"] == pytest.approx({"queries": 2, "accuracy": 0.45, "balanced": 0.3})
    assert m["no_history"]["path_shape"]["accuracy"] == pytest.approx(0.75)
    md = means_markdown(acc)
    assert "| q1 | 0.900 (0.500) | 0.500 (0.250) |" in md
    assert "| **mean, path-shape (2)** | **0.450** (0.300) | **0.750** (0.500) |" in md
    assert "path-shape" not in means_markdown({s: {"q1": v["q1"]} for s, v in acc.items()})


def test_noisy_executions_join_the_pool_read_from_measured_poses_answered_from_true_ones(parts, tmp_path):
    """Exact executions add copies equal to their lattice items (inputs, answers, headings);
    noisy ones keep the commands' prompts and the answers of what was done, and read the
    geometry from the true poses."""
    from bitnav.queries import answer_from_poses
    from bitnav.training.align import AlignConfig, _alignment_pool, build_model, noisy_pool

    kw = dict(checkpoint=str(parts / "enc"), lm="hf:" + str(parts / "lm"), random_trajectories=10,
              train_groups=str(parts / "g.parquet"), queries=("q1", "q2", "distance"), progress=False,
              aux_weight=0.1, aux_heading=True, motion_noise_share=0.5)
    exact = AlignConfig(out=str(tmp_path / "e"), motion_noise=("exact",), **kw)
    tlm = build_model(exact)
    pool, feats, targets, _, labels = _alignment_pool(exact, tlm, True, True)
    plain = AlignConfig(out=str(tmp_path / "p"), **kw)
    pool0, feats0, targets0, _, labels0 = _alignment_pool(plain, tlm, True, True)
    n0, n_r2r = len(pool0), len(pool0) - 10
    chosen, _ = noisy_pool(exact, pool0, tlm.encoder.kinematics)
    assert len(pool) == n0 + round(0.5 * n_r2r) == n0 + len(chosen) and all(i >= 10 for i in chosen)
    idx = torch.as_tensor(chosen)
    torch.testing.assert_close(feats[n0:], feats0[idx], atol=1e-5, rtol=1e-5)
    for q in exact.queries:
        assert targets[q][n0:] == [targets0[q][i] for i in chosen]
    assert torch.equal(labels["heading"][n0:], labels0["heading"][idx])

    harsh = AlignConfig(out=str(tmp_path / "h"), motion_noise=("harsh",), motion_noise_levels=(3.0, 3.0), **kw)
    pool, feats, targets, _, labels = _alignment_pool(harsh, tlm, True, True)
    _, runs = noisy_pool(harsh, pool0, tlm.encoder.kinematics)
    assert [p.tolist() for p in pool[n0:]] == [pool0[i].tolist() for i in chosen]  # the commands, for the prompts
    assert targets["q2"][n0:] == [targets0["q2"][i] for i in chosen]
    assert targets["distance"][n0:] == [answer_from_poses("distance", r.commands, r.true_poses)[0] for r in runs]
    assert targets["distance"][n0:] != [targets0["distance"][i] for i in chosen]  # at 3x harsh, some paths change bins
    assert (feats[n0:] - feats0[idx]).abs().max() > 1e-3
    # boundary items of the noisy executions by their true heading, the rest by their commands
    from bitnav.queries import near_heading_edge, on_boundary
    from bitnav.training.align import boundary_flags

    edges = AlignConfig(out=str(tmp_path / "b"), motion_noise=("harsh",), motion_noise_levels=(3.0, 3.0),
                        boundary_weights={"q1": 3.0, "q2": 2.0}, boundary_from_poses=True, **kw)
    flags = boundary_flags(edges, pool, runs, tlm.encoder.kinematics)
    assert flags["q1"][:n0].tolist() == on_boundary("q1", pool[:n0]).tolist()
    assert flags["q1"][n0:].tolist() == [near_heading_edge("q1", r.true_poses) for r in runs]
    assert flags["q1"][n0:].tolist() != on_boundary("q1", pool[n0:]).tolist()  # the poses' edges, not the commands'
    assert flags["q2"].tolist() == on_boundary("q2", pool).tolist()
    with pytest.raises(InputError, match="boundary_from_poses needs"):
        AlignConfig(out=str(tmp_path / "x"), boundary_from_poses=True, **kw)
    with pytest.raises(InputError, match="motion model"):
        AlignConfig(out=str(tmp_path / "x"), motion_noise=("no_such_robot",), **kw)
    with pytest.raises(InputError, match="summary"):
        AlignConfig(out=str(tmp_path / "x"), motion_noise=("exact",), projector_input="summary",
                    **{k: v for k, v in kw.items()})
    r = subprocess.run([sys.executable, "-m", "bitnav", *_align_args(parts, tmp_path / "bad", "--motion-noise", "mars")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
