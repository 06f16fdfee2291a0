"""Linear probes: what the embedding knows beyond its group.

Logistic regression is fitted on held-out random trajectories (not the training groups)
to read a query's answer from the frozen encoder's output, and scored on other random
trajectories. The contrastive objective is asked to forget what the augmentations change
(action counts, for instance), so the probe on z can fall below the probe on the pooled
vector h-bar: that gap is what the projector's input choice is about.
"""

from __future__ import annotations

import numpy as np

from ..data.procedural import evaluation_trajectories, random_trajectories
from ..errors import InputError
from ..models.encoder import TrajectoryEncoder
from ..queries import answers


def linear_probe(model: TrajectoryEncoder, queries=("q1", "q2"), outputs=("z", "pooled"),
                 n_train: int = 4000, seed: int = 1234, eval_protocol: bool = True,
                 class_weight: str | None = None) -> dict:
    """Fit and score one logistic-regression probe per (query, output).

    Args:
        eval_protocol: score on the Sec. IV-C evaluation set (lengths 20-124, 10 each);
            otherwise on 1,000 further random trajectories.
        class_weight: ``"balanced"`` weighs each training class by the inverse of its
            frequency, so that a rare answer (Q1 ``behind``) is read as well as the embedding
            allows rather than as often as it occurs.
    Returns:
        ``{output: {query: accuracy}}``, per answer class ``per_class[output][query]``
        (accuracy among the test items whose canonical answer is that class, and ``n``),
        ``balanced[output][query]`` (their mean), the sizes, and the majority-class accuracy.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    train = random_trajectories(n_train, seed)
    test = evaluation_trajectories() if eval_protocol else random_trajectories(1000, seed + 1)
    result = {"n_train": n_train, "n_test": len(test), "class_weight": class_weight, "majority": {},
              "per_class": {}, "balanced": {}}
    feats = {o: (model.embed_actions(train, output=o), model.embed_actions(test, output=o)) for o in outputs}
    for q in queries:
        y_train, _ = answers(q, train)
        y_test, correct = answers(q, test)
        classes, counts = np.unique(y_train, return_counts=True)
        if len(classes) < 2:
            raise InputError(f"n_train {n_train}: the probe's training trajectories give {q} one answer only "
                             f"({str(classes[0])!r}); give more")
        result["majority"][q] = float(np.mean([classes[np.argmax(counts)] in c for c in correct]))
        for o in outputs:
            clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=3000, C=1.0, class_weight=class_weight))
            clf.fit(feats[o][0], y_train)
            hit = np.array([p in c for p, c in zip(clf.predict(feats[o][1]), correct)])
            result.setdefault(o, {})[q] = float(hit.mean())
            per = {str(a): {"accuracy": float(hit[np.asarray(y_test) == a].mean()),
                            "n": int((np.asarray(y_test) == a).sum())} for a in sorted(set(y_test))}
            result["per_class"].setdefault(o, {})[q] = per
            result["balanced"].setdefault(o, {})[q] = float(np.mean([v["accuracy"] for v in per.values()]))
    return result
