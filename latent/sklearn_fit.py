"""The scikit-learn side of `latent.clustering`: numpy in, numpy out, no JAX, so that worker
processes fitting many runs' regions start quickly (`clustering.fit_clusters_many`)."""

from __future__ import annotations

import numpy as np

# the ClusterConfig fields a fit reads
FIT_OPTIONS = ("method", "n_regions", "covariance_type", "n_init", "max_iter", "tol",
               "reg_covar", "blas_threads")


def _full_precisions_cholesky(gmm, k: int, d: int) -> np.ndarray:
    """scikit-learn's precisions_cholesky_ of any covariance type as [K, d, d]."""
    pc = gmm.precisions_cholesky_
    return {"full": lambda: pc,
            "tied": lambda: np.broadcast_to(pc, (k, d, d)),
            "diag": lambda: np.stack([np.diag(p) for p in pc]),
            "spherical": lambda: pc[:, None, None] * np.eye(d)[None],
            }[gmm.covariance_type]()


def _iteration_options(o: dict) -> dict:
    return {k: o[k] for k in ("max_iter", "tol") if o[k] is not None}


def _fit_gmm(x, o: dict, seed: int):
    from sklearn.mixture import GaussianMixture

    gmm = GaussianMixture(o["n_regions"], covariance_type=o["covariance_type"],
                          n_init=o["n_init"], reg_covar=o["reg_covar"], random_state=seed,
                          **_iteration_options(o)).fit(x)
    k, d = gmm.means_.shape
    return np.log(gmm.weights_), gmm.means_, _full_precisions_cholesky(gmm, k, d)


def _fit_kmeans(x, o: dict, seed: int):
    from sklearn.cluster import KMeans

    km = KMeans(o["n_regions"], n_init=o["n_init"], random_state=seed,
                **_iteration_options(o)).fit(x)
    k, d = km.cluster_centers_.shape
    return np.zeros(k), km.cluster_centers_, np.broadcast_to(np.eye(d), (k, d, d)).copy()


_FITTERS = {"gmm": _fit_gmm, "kmeans": _fit_kmeans}


def fit(x: np.ndarray, options: dict, seed: int) -> tuple:
    """(log weights [K], means [K, d], precision Cholesky factors [K, d, d]) of one fit of
    options["method"] on x [n, d] (float64, checked by the caller)."""
    from threadpoolctl import threadpool_limits

    if options["blas_threads"] is None:
        return _FITTERS[options["method"]](x, options, int(seed))
    with threadpool_limits(limits=options["blas_threads"], user_api="blas"):
        return _FITTERS[options["method"]](x, options, int(seed))
