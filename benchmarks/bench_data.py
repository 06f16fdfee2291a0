"""Benchmark the dataset build alone (the same as `bitnav bench --only data`).

    .venv/bin/python benchmarks/bench_data.py [--vlnce DIR] [--json OUT.json]
"""

import argparse
import json

from bitnav.bench.common import environment
from bitnav.bench.data import bench_data

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--vlnce", default=None)
ap.add_argument("--split", default="train")
ap.add_argument("--json", default=None)
a = ap.parse_args()
res = {"data": bench_data(a.vlnce, a.split), "environment": environment()}
print(json.dumps(res, indent=2))
if a.json:
    with open(a.json, "w") as f:
        json.dump(res, f, indent=2)
