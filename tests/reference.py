"""Independent, explicit-loop references used by the tests (deliberately naive)."""

import math

import numpy as np


def motion_features_loop(actions, d=0.25, alpha_deg=15.0):
    """Eq. (3)-(6) step by step: 7-D [c_x, c_y, sin, cos, d_theta, f_fwd, f_turn]."""
    alpha = math.radians(alpha_deg)
    cx = cy = theta = 0.0
    rows = []
    for a in actions:
        dth = alpha if a == 2 else (-alpha if a == 3 else 0.0)
        theta += dth
        if a == 1:
            cx += d * math.cos(theta)
            cy += d * math.sin(theta)
        rows.append([cx, cy, math.sin(theta), math.cos(theta), dth, float(a == 1), float(a in (2, 3))])
    return np.array(rows)



def naive_retrieval_metrics(emb, labels, ks=(1, 5, 9), metric: str = "cosine") -> dict[str, float]:
    """Loop-per-query reference of ``bitnav.evaluation.retrieval.retrieval_metrics``."""
    x = np.asarray(emb, dtype=np.float64)
    y = np.asarray(labels)
    res = {f"recall@{k}": [] for k in ks} | {f"recall@{k}_paper": [] for k in ks} | {f"hit@{k}": [] for k in ks}
    res["precision@1"], res["map@r"] = [], []
    for i in range(len(x)):
        n_pos = int((y == y[i]).sum() - 1)
        if n_pos == 0:
            continue
        if metric == "cosine":
            sim = x @ x[i]
        else:
            sim = -((x - x[i]) ** 2).sum(1)
        sim[i] = -np.inf
        order = np.argsort(-sim, kind="stable")
        rel = (y[order] == y[i]).astype(float)
        for k in ks:
            res[f"recall@{k}"].append(rel[:k].sum() / min(k, n_pos))
            res[f"recall@{k}_paper"].append(rel[:k].sum() / n_pos)
            res[f"hit@{k}"].append(float(rel[:k].sum() > 0))
        res["precision@1"].append(rel[0])
        prec = np.cumsum(rel[:n_pos]) / np.arange(1, n_pos + 1)
        res["map@r"].append((prec * rel[:n_pos]).sum() / n_pos)
    return {k: float(np.mean(v)) for k, v in res.items()}



# ---------------------------------------------------------------- trajectory queries, one loop each

def _walk(actions, d=0.25, alpha_deg=15.0):
    """Positions after each step (the start first) and the final heading in degrees, by hand."""
    x = y = 0.0
    heading = 0.0  # degrees, counter-clockwise
    pts = [(0.0, 0.0)]
    for a in actions:
        if a == 2:
            heading += alpha_deg
        elif a == 3:
            heading -= alpha_deg
        elif a == 1:
            x += d * math.cos(math.radians(heading))
            y += d * math.sin(math.radians(heading))
        pts.append((x, y))
    return pts, heading


def q1_loop(actions):
    _, h = _walk(actions)
    h = round(h) % 360
    return {"same"} if h == 0 else {"behind"} if h == 180 else {"left"} if h < 180 else {"right"}


def q2_loop(actions):
    counts = {"forward": 0, "turn left": 0, "turn right": 0}
    for a in actions:
        if a in (1, 2, 3):
            counts[{1: "forward", 2: "turn left", 3: "turn right"}[a]] += 1
    top = max(counts.values())
    return {k for k, v in counts.items() if v == top}


def home_direction_loop(actions):
    pts, h = _walk(actions)
    x, y = pts[-1]
    if math.hypot(x, y) < 0.25:
        return {"here"}
    bearing = math.degrees(math.atan2(-y, -x)) - h
    while bearing <= -180:
        bearing += 360
    while bearing > 180:
        bearing -= 360
    out = set()
    eps = 1e-6
    if -45 - eps <= bearing <= 45 + eps:
        out.add("ahead")
    if 45 - eps <= bearing <= 135 + eps:
        out.add("left")
    if -135 - eps <= bearing <= -45 + eps:
        out.add("right")
    if bearing >= 135 - eps or bearing <= -135 + eps:
        out.add("behind")
    return out


def distance_bin(d):
    for edge, name in ((1, "<1 m"), (3, "1-3 m"), (6, "3-6 m"), (10, "6-10 m")):
        if d < edge:
            return name
    return ">=10 m"


def farthest_loop(actions):
    pts, _ = _walk(actions)
    return {distance_bin(max(math.hypot(x, y) for x, y in pts))}


def revisit_loop(actions, near=0.5, away=2.0):
    pts, _ = _walk(actions)
    for i in range(len(pts)):
        far = 0.0
        for j in range(i + 1, len(pts)):
            dist = math.dist(pts[i], pts[j])
            far = max(far, dist)
            if far >= away and dist < near:
                return {"yes"}
    return {"no"}


def turning_half_loop(actions):
    h = len(actions) // 2
    first = sum(1 for a in actions[:h] if a in (2, 3))
    second = sum(1 for a in actions[h:] if a in (2, 3))
    return {"equal"} if first == second else {"first"} if first > second else {"second"}


def first_turn_loop(actions):
    for a in actions:
        if a in (2, 3):
            return {"left" if a == 2 else "right"}
    return {"none"}
