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
from ..models.encoder import TrajectoryEncoder
from ..queries import answers


def linear_probe(model: TrajectoryEncoder, queries=("q1", "q2"), outputs=("z", "pooled"),
                 n_train: int = 4000, seed: int = 1234, eval_protocol: bool = True) -> dict:
    """Fit and score one logistic-regression probe per (query, output).

    Args:
        eval_protocol: score on the Sec. IV-C evaluation set (lengths 20-124, 10 each);
            otherwise on 1,000 further random trajectories.
    Returns:
        ``{output: {query: accuracy}}`` plus the sizes and the majority-class accuracy.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    train = random_trajectories(n_train, seed)
    test = evaluation_trajectories() if eval_protocol else random_trajectories(1000, seed + 1)
    result = {"n_train": n_train, "n_test": len(test), "majority": {}}
    feats = {o: (model.embed_actions(train, output=o), model.embed_actions(test, output=o)) for o in outputs}
    for q in queries:
        y_train, _ = answers(q, train)
        _, correct = answers(q, test)
        classes, counts = np.unique(y_train, return_counts=True)
        result["majority"][q] = float(np.mean([classes[np.argmax(counts)] in c for c in correct]))
        for o in outputs:
            clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=3000, C=1.0))
            clf.fit(feats[o][0], y_train)
            pred = clf.predict(feats[o][1])
            result.setdefault(o, {})[q] = float(np.mean([p in c for p, c in zip(pred, correct)]))
    return result
