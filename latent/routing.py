"""Routing: which region a test point belongs to when its own label may not be used.

The paper's weighted MSE (eqs. 3-4) predicts each test point with the model of the region the
point was clustered into. A method whose regions are cut by the outcome (OutcomeIM, and in
part LatentIM, whose triplet holds the outcome) so uses the answer to pick the model. A forward
model in use sees only its inputs, so routing gives each test point the region that the
majority of its nearest explorable rows in the model's input space (I_enc, action, as scaled
for the models) belong to. Only test rows change; what exploration samples keeps its labels.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class RoutingConfig:
    """neighbours: explorable rows that vote for a test point's region (k of a k-NN classifier,
    Euclidean, fitted per run on that run's explorable rows and their region labels)."""

    neighbours: int = 15

    def __post_init__(self):
        if self.neighbours < 1:
            raise ValueError(f"RoutingConfig.neighbours must be >= 1, got {self.neighbours}")


def route_tests(labels, tests, inputs, cfg: RoutingConfig = RoutingConfig()) -> np.ndarray:
    """labels [R, N] int, tests [R, N] bool, inputs [N, D] -> labels [R, N] whose test rows hold
    the region their inputs' neighbours vote for (ties: the lowest label); other rows as given."""
    from sklearn.neighbors import KNeighborsClassifier

    labels, tests = np.asarray(labels), np.asarray(tests, bool)
    x = np.asarray(inputs, np.float32)
    if labels.shape != tests.shape or labels.ndim != 2 or labels.shape[1] != len(x):
        raise ValueError(f"labels {labels.shape} and tests {tests.shape} must both be [R, N] "
                         f"with N = {len(x)} input rows")
    out = labels.copy()
    for r, (lab, test) in enumerate(zip(labels, tests, strict=True)):
        train = ~test
        if not train.any():
            raise ValueError(f"run {r} has no explorable rows to route its test rows by")
        if not test.any():
            continue
        k = min(cfg.neighbours, int(train.sum()))
        clf = KNeighborsClassifier(k, algorithm="kd_tree").fit(x[train], lab[train])
        out[r, test] = clf.predict(x[test])
    return out
