"""How much a Bi-GRU's z reads its backward direction.

    python tools/direction_share.py models/bite_r2r_7d_bigru_from_gru [MORE ...] --json OUT.json

For each encoder, on the official actions of every val_unseen path: the cosine of z with z
recomputed after the backward direction's parts of h-bar are set to zero (with
``mean`` pooling the backward half of the mean; with ``mean_ends`` also the backward output
at the first step), and the norms of the columns of W_1 that read each part. A Bi-GRU whose z
barely moves without its backward direction is a causal encoder in all but name. The same
numbers for the forward direction are beside them.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from bitnav.evaluation.cross_source import real_executions
from bitnav.io import write_json
from bitnav.models import TrajectoryEncoder


def direction_share(model: TrajectoryEncoder, trajectories, batch_size: int = 256) -> dict:
    cfg = model.config
    if cfg.arch != "bigru":
        raise SystemExit(f"direction_share: {cfg.arch} has one direction")
    H = cfg.hidden_size
    parts = {"forward": [slice(0, H)], "backward": [slice(H, 2 * H)]}
    if cfg.pooling == "mean_ends":
        parts["forward"].append(slice(2 * H, 3 * H))
        parts["backward"].append(slice(3 * H, 4 * H))
    cos = {k: [] for k in parts}
    model.eval()
    with torch.no_grad():
        for i in range(0, len(trajectories), batch_size):
            x, lengths = model.featurize(trajectories[i:i + batch_size])
            out = model(x, lengths)
            for name, cols in parts.items():
                pooled = out.pooled.clone()
                for c in cols:
                    pooled[:, c] = 0
                cos[name].append((out.z * model.head_outputs(pooled).z).sum(-1).numpy())
    W1 = model.head.fc1.weight.detach()
    res = {}
    for name, cols in parts.items():
        c = np.concatenate(cos[name])
        res[f"without_{name}"] = {"cos_median": float(np.median(c)), "cos_p10": float(np.quantile(c, 0.1)),
                                  "cos_min": float(c.min())}
        res[f"W1_norm_{name}"] = float(torch.cat([W1[:, s] for s in cols], dim=1).norm())
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", help="Bi-GRU encoder folders")
    p.add_argument("--vlnce", default=None, help="VLN-CE data folder (default: $BITNAV_DATA, else ../shared/data/...)")
    p.add_argument("--json", help="write the figures here")
    a = p.parse_args()
    gt = real_executions(a.vlnce, "val_unseen", ["greedy"], progress=False)["gt"]
    out = {"split": "val_unseen", "trajectories": len(gt), "encoders": {}}
    print(f"z without one direction's parts of h-bar, {len(gt)} val_unseen official paths")
    print(f"  {'encoder':40s} {'drop':9s} {'cos median':>10s} {'p10':>7s} {'min':>7s} {'|W1 cols|':>9s}")
    for ck in a.checkpoints:
        res = direction_share(TrajectoryEncoder.from_pretrained(ck), gt)
        out["encoders"][ck] = res
        for d in ("forward", "backward"):
            r = res[f"without_{d}"]
            print(f"  {ck:40s} {d:9s} {r['cos_median']:10.4f} {r['cos_p10']:7.4f} {r['cos_min']:7.4f} "
                  f"{res[f'W1_norm_{d}']:9.3f}")
    if a.json:
        write_json(a.json, out)


if __name__ == "__main__":
    main()
