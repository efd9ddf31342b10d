"""Routing: which region a test point belongs to when its own label may not be used.

The paper's weighted MSE (eqs. 3-4) predicts each test point with the model of the region the
point was clustered into. A method whose regions are cut by the outcome (OutcomeIM, and in
part LatentIM, whose triplet holds the outcome) so uses the answer to pick the model. A forward
model in use sees only its inputs, so routing gives each test point the region that the
majority of its nearest explorable rows in the model's input space (I_enc, action, as scaled
for the models) belong to. Only test rows change; what exploration samples keeps its labels.

The metric (`RoutingConfig.levels`): the inputs are first mapped to integers 0..levels-1, one
scale for every column (so distances keep their proportions, the translation per column does not
matter), and squared Euclidean distances are taken between those. They are then exact integers
below 2**24, the same in float32 and float64 and in any order of summation, so equal distances
are ties on any device; a tie at the k-th place goes to the lower row index, a tied vote to the
lowest label. The paper's inputs are a grid (one code per object, actions on a grid of radii,
directions and gripper states), where such ties are common. `levels=0` takes the distances of
the raw float inputs instead (the metric of results made before `levels` existed): ties then
depend on rounding, and the engines may disagree on them (on the paper preset's v2 pool, 8
runs, in 9 (LatentIM) and 346 (OutcomeIM) of 73,915 test rows).

Two engines (`RoutingConfig.engine`), with `levels` > 0 giving the same labels (tested):
"sklearn", scikit-learn's k-d tree (float64) for the k-th distance and every row within it,
ranked here by (distance, row index); and "jax", brute force in blocks of test rows, every run
in one compiled program on the device. "auto" (the default) takes "jax" on an accelerator,
"sklearn" on a CPU, where the k-d tree is faster.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

ENGINES = ("auto", "sklearn", "jax")
EXACT_BELOW = 2 ** 24  # integers below it are exact in float32, and so are their sums


@dataclasses.dataclass(frozen=True)
class RoutingConfig:
    """neighbours: explorable rows that vote for a test point's region (k of a k-NN classifier,
    Euclidean, fitted per run on that run's explorable rows and their region labels).
    levels: integer levels of the inputs the distances are taken on (module docstring); 0:
    the raw float inputs. At most those that keep a squared distance exact (below 2**24: 1,137
    for the models' 13 inputs).
    engine: "auto", "sklearn" or "jax" (module docstring); with levels > 0 a choice of speed
    only, so it is hashed only when set."""

    neighbours: int = 15
    # omitted at 0: configs from before this field hash as they did, their metric unchanged
    levels: int = dataclasses.field(default=1024, metadata={"omit_when": 0})
    engine: str = dataclasses.field(default="auto", metadata={"omit_when_default": True})

    def __post_init__(self):
        if self.neighbours < 1:
            raise ValueError(f"RoutingConfig.neighbours must be >= 1, got {self.neighbours}")
        if self.levels < 0 or self.levels == 1:
            raise ValueError(f"RoutingConfig.levels must be 0 (raw inputs) or >= 2, got "
                             f"{self.levels}")
        if self.engine not in ENGINES:
            raise ValueError(f"RoutingConfig.engine must be one of {ENGINES}, got "
                             f"{self.engine!r}")

    def resolved_engine(self) -> str:
        """The engine that runs: "auto" is "jax" on an accelerator, else "sklearn"; with the
        raw inputs (levels 0) "auto" is "sklearn", the engine those results were made with."""
        if self.engine != "auto":
            return self.engine
        return "jax" if self.levels and jax.default_backend() != "cpu" else "sklearn"


def quantised(inputs, levels: int) -> np.ndarray:
    """inputs [N, D] -> float32 integers in 0..levels-1: (x - column minimum) times one scale
    for all columns, (levels - 1) over the widest column's range, rounded. Raises where a
    squared distance could exceed the exact range (D (levels - 1)**2 >= 2**24)."""
    x = np.asarray(inputs, np.float64)
    if x.shape[1] * (levels - 1) ** 2 >= EXACT_BELOW:
        top = int(np.sqrt((EXACT_BELOW - 1) / x.shape[1])) + 1
        raise ValueError(f"RoutingConfig.levels = {levels} is too many for {x.shape[1]} inputs: "
                         f"squared distances would not be exact; at most {top}")
    lo = x.min(axis=0)
    span = float((x.max(axis=0) - lo).max())
    scale = (levels - 1) / span if span > 0 else 0.0
    return np.rint((x - lo) * scale).astype(np.float32)


def _check(labels, tests, inputs, levels: int = 0):
    """Checked labels, tests and the inputs the distances are taken on (quantised where
    levels > 0)."""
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
    return labels, tests, (quantised(x, levels) if levels else x)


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
    By cfg's engine (`RoutingConfig.resolved_engine`)."""
    if cfg.resolved_engine() == "jax":
        return route_tests_jax(labels, tests, inputs, cfg)
    return route_tests_sklearn(labels, tests, inputs, cfg)


def route_tests_jax(labels, tests, inputs, cfg: RoutingConfig = RoutingConfig(),
                    block: int = 128) -> np.ndarray:
    """`route_tests` on the device (block: test rows per distance block; memory block x N x D
    floats)."""
    labels, tests, x = _check(labels, tests, inputs, cfg.levels)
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
    votes = np.asarray(_knn_votes(*jax.device_put((np.asarray(x), np.asarray(labels, np.int32),
                                                   ~np.asarray(tests), queries)), k=k,
                                  n_labels=int(labels.max()) + 1, block=block))
    for r in range(len(labels)):
        out[r, queries[r, :n_test[r]]] = votes[r, :n_test[r]]
    return out


def route_tests_sklearn(labels, tests, inputs, cfg: RoutingConfig = RoutingConfig()):
    """`route_tests` with scikit-learn, one run after another: with levels > 0 its k-d tree
    finds each test row's k-th distance and every explorable row within it, which are ranked
    by (distance, row index); with levels 0 its KNeighborsClassifier votes (ties as its k-d
    tree leaves them)."""
    from sklearn.neighbors import KDTree, KNeighborsClassifier

    labels, tests, x = _check(labels, tests, inputs, cfg.levels)
    out = labels.copy()
    n_labels = int(labels.max()) + 1 if labels.size else 1
    for r, (lab, test) in enumerate(zip(labels, tests, strict=True)):
        train = ~test
        if not test.any():
            continue
        k = min(cfg.neighbours, int(train.sum()))
        if not cfg.levels:
            clf = KNeighborsClassifier(k, algorithm="kd_tree", n_jobs=-1)
            out[r, test] = clf.fit(x[train], lab[train]).predict(x[test])
            continue
        xt, xq = x[train].astype(np.float64), x[test].astype(np.float64)
        tree = KDTree(xt)
        kth = np.rint(tree.query(xq, k=k)[0][:, -1] ** 2)  # an exact integer
        # every row within the k-th distance: the squared distances are integers, so half a
        # unit more takes in all rows tied at the k-th place and none beyond
        within = tree.query_radius(xq, r=np.sqrt(kth + 0.5))
        query = np.repeat(np.arange(len(xq)), [len(w) for w in within])
        row = np.concatenate(within)
        d2 = np.sum(np.square(xt[row] - xq[query]), axis=1)
        order = np.lexsort((row, d2, query))  # by query, then distance, then row index
        query, row = query[order], row[order]
        rank = np.arange(len(row)) - np.searchsorted(query, query)
        keep = rank < k
        votes = np.zeros((len(xq), n_labels), np.int64)
        np.add.at(votes, (query[keep], lab[train][row[keep]]), 1)
        out[r, test] = np.argmax(votes, axis=1)  # a tied vote: the lowest label
    return out
