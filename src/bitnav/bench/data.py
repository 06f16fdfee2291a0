"""Dataset build of the train groups with motion features, against a per-trajectory loop."""

from __future__ import annotations

import os
import tempfile
import time

from ..data.augment import AugmentConfig
from ..data.groups import build_groups, write_groups
from ..data.procedural import r2r_like_sources
from ..data.sources import vlnce_sources
from ..features import motion_features, motion_features_ragged


def bench_data(vlnce: str | None = None, split: str = "train", procedural: int | None = None) -> dict:
    t = {}
    t0 = time.perf_counter()
    if procedural:
        sources, used = r2r_like_sources(procedural), "procedural"
    else:
        sources, used, _ = vlnce_sources(vlnce, split, "auto", progress=False)
    t["sources_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    table, stats = build_groups(sources, AugmentConfig(), seed=0, progress=False)
    t["augment_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, offsets = motion_features_ragged(table.actions, "7d")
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
    return {"split": split if not procedural else None, "source": used, "groups": stats["groups"],
            "trajectories": stats["trajectories"], "feature_rows": int(offsets[-1]),
            **{k: round(v, 3) for k, v in t.items()}, "total_s": round(total, 3),
            "features_speedup_vs_loop": round(t["features_loop_s"] / t["features_s"], 2)}
