"""Benchmark: build the R2R train groups (about 36,000 trajectories) with 7-D features.

    .venv/bin/python benchmarks/bench_data.py [--vlnce DIR] [--json OUT.json]

Stages timed separately: follower on every reference path, augmentation into groups,
motion features for every trajectory (one vectorised call), and the Parquet write. The
features pass is also timed against a per-trajectory loop, the obvious alternative.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np
import torch

from bitnav.data.augment import AugmentConfig
from bitnav.data.groups import build_groups, write_groups
from bitnav.data.sources import vlnce_sources
from bitnav.features import motion_features, motion_features_ragged


def run(vlnce: str | None, split: str = "train") -> dict:
    t = {}
    t0 = time.perf_counter()
    sources, used, _ = vlnce_sources(vlnce, split, "auto", progress=False)
    t["sources_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    table, stats = build_groups(sources, AugmentConfig(), seed=0, progress=False)
    t["augment_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    feats, offsets = motion_features_ragged(table.actions, "7d")
    t["features_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for a in table.actions:
        motion_features(a, "7d")
    t["features_loop_s"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        write_groups(os.path.join(d, "g.parquet"), table, {"bench": True})
        t["write_s"] = time.perf_counter() - t0
    total = t["sources_s"] + t["augment_s"] + t["features_s"] + t["write_s"]
    return {
        "benchmark": "data_build", "split": split, "source": used,
        "groups": stats["groups"], "trajectories": stats["trajectories"], "feature_rows": int(offsets[-1]),
        **{k: round(v, 3) for k, v in t.items()}, "total_s": round(total, 3),
        "features_speedup_vs_loop": round(t["features_loop_s"] / t["features_s"], 1),
        "threads": torch.get_num_threads(), "cpus": os.cpu_count(), "python": platform.python_version(),
        "numpy": np.__version__, "processor": platform.processor() or platform.machine(),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vlnce", default=None)
    ap.add_argument("--split", default="train")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    res = run(a.vlnce, a.split)
    print(json.dumps(res, indent=2))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)
