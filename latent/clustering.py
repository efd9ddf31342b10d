"""Regions as clusters: a Gaussian mixture (paper) or k-means (Appendix), fitted by scikit-learn.

A fit returns `ClusterParams`, a pytree of arrays from which `assign` (pure JAX: jittable and
vmappable over runs) gives every point its region. Both methods share one form: a point's region
is argmax_k log w_k + log N(x; mu_k, P_k^-1) with P_k = L_k L_k^T. For a GMM these are
scikit-learn's weights, means and precisions_cholesky_, so `assign` reproduces
`GaussianMixture.predict`; k-means is the special case of equal weights and identity precisions
(nearest centre).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from latent import sklearn_fit

CLUSTER_METHODS = ("gmm", "kmeans")
COVARIANCE_TYPES = ("full", "tied", "diag", "spherical")


@dataclasses.dataclass(frozen=True)
class ClusterConfig:
    """How regions are found (paper Section III-C, Appendix).

    method: "gmm" (paper: sklearn.mixture.GaussianMixture) or "kmeans" (sklearn.cluster.KMeans).
    n_regions: number of regions (paper: 5; the Appendix sweeps 2-7).
    covariance_type: GMM covariance form (scikit-learn's default "full").
    n_init: restarts, the best kept (scikit-learn's defaults: 1 for both here).
    max_iter: EM / Lloyd iterations; None: scikit-learn's default (GMM 100, k-means 300).
    tol: convergence tolerance; None: scikit-learn's default (GMM 1e-3, k-means 1e-4).
    reg_covar: added to the GMM covariances' diagonals (scikit-learn's default).
    canonical_order: number the regions by decreasing bootstrap size (ties: fit order), so that
      region 0 is the largest; the partition is unchanged.
    blas_threads: BLAS threads during a fit (threadpoolctl); None leaves them as they are. On
      bootstrap-sized data (hundreds of points, d <= 18) one thread is fastest: with OpenBLAS's
      default of one per core, a 200-point GMM fit took 1 s instead of 0.03 s on a 2-core CPU.
    workers: processes for a batch of runs' fits (`fit_clusters_many`): 1 fits them one after
      another here; n > 1 in n joblib (loky) worker processes; 0 (default) one per core, at
      most one per fit, when the batch has at least `parallel_min_fits` fits, else here. A GMM
      fit on the paper's 700-point bootstraps takes ~75 ms, serial in Python (the paper run's
      regions stage was mostly these). Each fit is seeded: the same results either way.
    parallel_min_fits: the smallest batch that `workers=0` fits in parallel (the worker pool
      costs a few seconds to start, once per process).
    """

    method: str = "gmm"
    n_regions: int = 5
    covariance_type: str = "full"
    n_init: int = 1
    max_iter: int | None = None
    tol: float | None = None
    reg_covar: float = 1e-6
    canonical_order: bool = True
    blas_threads: int | None = 1
    workers: int = dataclasses.field(default=0, metadata={"result_neutral": True})
    parallel_min_fits: int = dataclasses.field(default=16, metadata={"result_neutral": True})

    def __post_init__(self):
        if self.method not in CLUSTER_METHODS:
            raise ValueError(f"ClusterConfig.method must be one of {CLUSTER_METHODS}, "
                             f"got {self.method!r}")
        if self.covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"ClusterConfig.covariance_type must be one of {COVARIANCE_TYPES}, "
                             f"got {self.covariance_type!r}")
        if self.n_regions < 1:
            raise ValueError(f"ClusterConfig.n_regions must be >= 1, got {self.n_regions}")
        if self.n_init < 1:
            raise ValueError(f"ClusterConfig.n_init must be >= 1, got {self.n_init}")
        if self.max_iter is not None and self.max_iter < 1:
            raise ValueError(f"ClusterConfig.max_iter must be None or >= 1, got {self.max_iter}")
        if self.tol is not None and not self.tol > 0:
            raise ValueError(f"ClusterConfig.tol must be None or > 0, got {self.tol}")
        if self.blas_threads is not None and self.blas_threads < 1:
            raise ValueError(f"ClusterConfig.blas_threads must be None or >= 1, "
                             f"got {self.blas_threads}")
        if self.workers < 0:
            raise ValueError(f"ClusterConfig.workers must be >= 0, got {self.workers}")
        if self.parallel_min_fits < 1:
            raise ValueError(f"ClusterConfig.parallel_min_fits must be >= 1, "
                             f"got {self.parallel_min_fits}")
        if not self.reg_covar >= 0:
            raise ValueError(f"ClusterConfig.reg_covar must be >= 0, got {self.reg_covar}")


@struct.dataclass
class ClusterParams:
    """What assigns a point to a region (see the module docstring). K regions, d dimensions."""

    log_weights: jax.Array  # [K]
    means: jax.Array  # [K, d]
    precisions_cholesky: jax.Array  # [K, d, d]


def assign(params: ClusterParams, x):
    """Region of each point of x [N, d] -> int32 [N]. Pure JAX; vmap over runs for [R, ...]."""
    y = jnp.einsum("nd,kde->nke", x, params.precisions_cholesky) - jnp.einsum(
        "kd,kde->ke", params.means, params.precisions_cholesky)[None]
    log_det = jnp.sum(jnp.log(jnp.diagonal(params.precisions_cholesky, axis1=-2, axis2=-1)),
                      axis=-1)
    score = params.log_weights + log_det - 0.5 * jnp.sum(jnp.square(y), axis=-1)
    return jnp.argmax(score, axis=-1).astype(jnp.int32)


_assign = jax.jit(assign)  # one program per shape (op by op, each operation compiles its own)

MIN_COMPONENTS = 8  # `padded_components` pads K up to this, or to the next power of two


def components_bucket(k: int) -> int:
    """The padded component count for K regions: MIN_COMPONENTS, or the next power of two."""
    return max(MIN_COMPONENTS, 1 << max(int(k) - 1, 0).bit_length())


def padded_components(params: ClusterParams, k: int | None = None) -> ClusterParams:
    """params (numpy or device leaves, with or without a leading run axis) with components
    appended up to k (default: `components_bucket`) that no point is assigned to: log weight
    -inf, zero mean, identity precisions (their score is -inf). `assign` gives the same labels,
    and one compiled `assign` serves every region count up to k, the paper's sweep over 2-7
    regions included. Returned as numpy arrays."""
    log_w, means, chol = (np.asarray(a) for a in (params.log_weights, params.means,
                                                   params.precisions_cholesky))
    n, d = log_w.shape[-1], means.shape[-1]
    k = components_bucket(n) if k is None else k
    if k < n:
        raise ValueError(f"cannot pad {n} components down to {k}")
    extra = k - n
    lead = log_w.shape[:-1]
    eye = np.broadcast_to(np.eye(d, dtype=chol.dtype), lead + (extra, d, d))
    return ClusterParams(
        log_weights=np.concatenate([log_w, np.full(lead + (extra,), -np.inf, log_w.dtype)], -1),
        means=np.concatenate([means, np.zeros(lead + (extra, d), means.dtype)], -2),
        precisions_cholesky=np.concatenate([chol, eye], -3))


def check_points(x, n_regions: int, what: str = "points") -> np.ndarray:
    """x as float64 [n, d], or a ValueError saying what is wrong with it."""
    x = np.asarray(x)
    if x.ndim != 2:
        raise ValueError(f"{what} must be a 2-D array [n, d], got shape {x.shape}")
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"{what} is empty (shape {x.shape})")
    if not np.issubdtype(x.dtype, np.number):
        raise ValueError(f"{what} must be numeric, got dtype {x.dtype}")
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        raise ValueError(f"{what} has {int(bad.sum())} rows with NaN or inf "
                         f"(first: {np.flatnonzero(bad)[:5].tolist()})")
    if x.shape[0] < n_regions:
        raise ValueError(f"{what} has {x.shape[0]} rows, fewer than n_regions={n_regions}")
    n_distinct = len(np.unique(x, axis=0))
    if n_distinct < n_regions:
        raise ValueError(f"{what} has {n_distinct} distinct rows, fewer than "
                         f"n_regions={n_regions}")
    return x.astype(np.float64)


def _fit_options(cfg: ClusterConfig) -> dict:
    """What sklearn_fit needs of cfg, as plain values (a worker then need not import JAX)."""
    return {f: getattr(cfg, f) for f in sklearn_fit.FIT_OPTIONS}


def _finish(raw: tuple, x: np.ndarray, cfg: ClusterConfig) -> ClusterParams:
    params = ClusterParams(*(np.asarray(a, np.float32) for a in raw))
    if cfg.canonical_order:
        counts = np.bincount(np.asarray(_assign(padded_components(params),
                                                x.astype(np.float32))),
                             minlength=cfg.n_regions)
        order = np.argsort(-counts, kind="stable")
        params = jax.tree.map(lambda a: a[order], params)
    return params


def fit_clusters(x, cfg: ClusterConfig = ClusterConfig(), seed: int = 0) -> ClusterParams:
    """Fit cfg.method with cfg.n_regions clusters on x [n, d] (scikit-learn, float64).

    Returns float32 ClusterParams (numpy leaves). `assign(params, x)` on the same points gives
    scikit-learn's own labels up to floating-point ties.
    """
    x = check_points(x, cfg.n_regions)
    return _finish(sklearn_fit.fit(x, _fit_options(cfg), int(seed)), x, cfg)


def fit_workers(cfg: ClusterConfig, n_fits: int) -> int:
    """How many processes `fit_clusters_many` uses for n_fits fits (1: this one)."""
    import os

    if cfg.workers:
        return max(1, min(cfg.workers, n_fits))
    if n_fits < cfg.parallel_min_fits:
        return 1
    return max(1, min(os.cpu_count() or 1, n_fits))


def fit_clusters_many(xs, cfg: ClusterConfig, seeds) -> list[ClusterParams]:
    """`fit_clusters(xs[i], cfg, seeds[i])` for every i, in worker processes when
    `fit_workers` says so (joblib's reusable loky pool); the same results as one by one."""
    xs = [check_points(x, cfg.n_regions) for x in xs]
    seeds = [int(s) for s in seeds]
    if len(xs) != len(seeds):
        raise ValueError(f"fit_clusters_many: {len(xs)} point sets but {len(seeds)} seeds")
    workers = fit_workers(cfg, len(xs))
    options = _fit_options(cfg)
    if workers == 1:
        raws = [sklearn_fit.fit(x, options, s) for x, s in zip(xs, seeds, strict=True)]
    else:
        from joblib import Parallel, delayed

        raws = Parallel(n_jobs=workers, backend="loky")(
            delayed(sklearn_fit.fit)(x, options, s) for x, s in zip(xs, seeds, strict=True))
    return [_finish(raw, x, cfg) for raw, x in zip(raws, xs, strict=True)]


def seed_from_key(key):
    """A scikit-learn random_state drawn from a JAX key (an int32 array; jittable)."""
    return jax.random.randint(key, (), 0, np.iinfo(np.int32).max)
