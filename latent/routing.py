"""Routing: which region a test point belongs to when its own label may not be used.

The paper's weighted MSE (eqs. 3-4) predicts each test point with the model of the region the
point was clustered into. A method whose regions are cut by the outcome (OutcomeIM, and in
part LatentIM, whose triplet holds the outcome) so uses the answer to pick the model. A forward
model in use sees only its inputs, so routing gives each test point the region that the
majority of its nearest explorable rows in the model's input space (I_enc, action, as scaled
for the models) belong to. Only test rows change; what exploration samples keeps its labels.

Two engines (`RoutingConfig.engine`): "sklearn" (the default), scikit-learn's
KNeighborsClassifier (k-d tree, float64, Euclidean, uniform votes, a tied vote to the lowest
label), its queries spread over the host's cores; and "jax", the same k-NN as brute force in
blocks of test rows, every run in one compiled program on the device, float32, a distance tie at
the k-th place to the lower row index. They agree wherever no two explorable rows are equally
far at the k-th place (tested). The paper's inputs are a grid (one code per object, actions on
a grid of radii, directions and gripper states), so such ties are common there: on the paper
preset's v2 pool, 8 runs, the engines' routed labels differed in 9 (LatentIM) and 346
(OutcomeIM) of 73,915 test rows. A scikit-learn k-d tree leaves the order of tied neighbours
unspecified, so no rule reproduces it; keep one engine within a study.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class RoutingConfig:
    """neighbours: explorable rows that vote for a test point's region (k of a k-NN classifier,
    Euclidean, fitted per run on that run's explorable rows and their region labels)."""

    neighbours: int = 15
    engine: str = dataclasses.field(default="sklearn", metadata={"omit_when_default": True})

    def __post_init__(self):
        if self.neighbours < 1:
            raise ValueError(f"RoutingConfig.neighbours must be >= 1, got {self.neighbours}")
        if self.engine not in ("sklearn", "jax"):
            raise ValueError(f"RoutingConfig.engine must be 'sklearn' or 'jax', got "
                             f"{self.engine!r}")


def _check(labels, tests, inputs):
    labels, tests = np.asarray(labels), np.asarray(tests, bool)
    x = np.asarray(inputs, np.float32)
    if labels.shape != tests.shape or labels.ndim != 2 or labels.shape[1] != len(x):
        raise ValueError(f"labels {labels.shape} and tests {tests.shape} must both be [R, N] "
                         f"with N = {len(x)} input rows")
    if labels.size and labels.min() < 0:
        raise ValueError(f"labels must be >= 0, got {labels.min()}")
    empty = np.flatnonzero(tests.all(axis=1))
    if len(empty):
        raise ValueError(f"run {empty[0]} has no explorable rows to route its test rows by")
    return labels, tests, x


@functools.partial(jax.jit, static_argnames=("k", "n_labels", "block"))
def _knn_votes(x, labels, train, queries, k: int, n_labels: int, block: int):
    """For each run r and each query row queries[r, j] (-1: padding), the label most of its k
    nearest training rows (train[r]) carry; [R, Q]."""

    def run(args):
        lab, tr, q = args

        def one_block(qb):
            diff = x[jnp.maximum(qb, 0)][:, None, :] - x[None, :, :]
            d = jnp.where(tr[None, :], jnp.sum(diff * diff, axis=-1), jnp.inf)
            neg, idx = jax.lax.top_k(-d, k)  # ties: the lower index first
            votes = jnp.where(jnp.isfinite(neg)[..., None],
                              jax.nn.one_hot(lab[idx], n_labels, dtype=jnp.int32), 0).sum(1)
            return jnp.argmax(votes, axis=-1)  # a tied vote: the lowest label

        return jax.lax.map(one_block, q.reshape(-1, block)).reshape(-1)

    return jax.lax.map(run, (labels, train, queries))


@functools.partial(jax.jit, static_argnames=("k", "n_labels"))
def route_points(x, labels, train, points, k: int, n_labels: int):
    """The region new points [Q, D] route to: the label most of their k nearest training rows
    of x [N, D] (train [N] bool, labels [N]) carry, as the "jax" engine decides (a distance tie
    to the lower row index, a tied vote to the lowest label). Pure JAX: vmap it over runs."""
    diff = points[:, None, :] - x[None, :, :]
    d = jnp.where(train[None, :], jnp.sum(diff * diff, axis=-1), jnp.inf)
    neg, idx = jax.lax.top_k(-d, k)
    votes = jnp.where(jnp.isfinite(neg)[..., None],
                      jax.nn.one_hot(labels[idx], n_labels, dtype=jnp.int32), 0).sum(1)
    return jnp.argmax(votes, axis=-1).astype(jnp.int32)


def route_tests(labels, tests, inputs, cfg: RoutingConfig = RoutingConfig()) -> np.ndarray:
    """labels [R, N] int, tests [R, N] bool, inputs [N, D] -> labels [R, N] whose test rows hold
    the region their inputs' neighbours vote for (ties: the lowest label); other rows as given.
    By cfg.engine."""
    if cfg.engine == "jax":
        return route_tests_jax(labels, tests, inputs, cfg)
    return route_tests_sklearn(labels, tests, inputs, cfg)


def route_tests_jax(labels, tests, inputs, cfg: RoutingConfig = RoutingConfig(),
                    block: int = 128) -> np.ndarray:
    """`route_tests` on the device (block: test rows per distance block; memory block x N x D
    floats)."""
    labels, tests, x = _check(labels, tests, inputs)
    out = labels.copy()
    n_test = tests.sum(axis=1)
    if not n_test.any():
        return out
    q = -(-int(n_test.max()) // block) * block
    queries = np.full((len(labels), q), -1, np.int32)
    for r, t in enumerate(tests):
        queries[r, :n_test[r]] = np.flatnonzero(t)
    # k as scikit-learn's: at most the run's explorable rows (padding votes are left out)
    k = min(cfg.neighbours, len(x))
    votes = np.asarray(_knn_votes(jnp.asarray(x), jnp.asarray(labels, jnp.int32),
                                  jnp.asarray(~tests), jnp.asarray(queries), k=k,
                                  n_labels=int(labels.max()) + 1, block=block))
    for r in range(len(labels)):
        out[r, queries[r, :n_test[r]]] = votes[r, :n_test[r]]
    return out


def route_tests_sklearn(labels, tests, inputs, cfg: RoutingConfig = RoutingConfig()):
    """`route_tests` with scikit-learn's KNeighborsClassifier, one run after another, each run's
    queries on every core."""
    from sklearn.neighbors import KNeighborsClassifier

    labels, tests, x = _check(labels, tests, inputs)
    out = labels.copy()
    for r, (lab, test) in enumerate(zip(labels, tests, strict=True)):
        train = ~test
        if not train.any():
            raise ValueError(f"run {r} has no explorable rows to route its test rows by")
        if not test.any():
            continue
        k = min(cfg.neighbours, int(train.sum()))
        clf = KNeighborsClassifier(k, algorithm="kd_tree", n_jobs=-1).fit(x[train], lab[train])
        out[r, test] = clf.predict(x[test])
    return out
