"""Regions that adapt during exploration: a Gaussian-mixture refit and region splits, in JAX.

The paper freezes its regions after bootstrapping and names their "assimilation and
accommodation" as future work. Here, every `refit_period` steps (a pure function, inside the
jitted exploration):

1. Refit: `refit_iterations` EM iterations of the run's mixture on the points of every
   interaction seen so far, warm-started from the current components. A warm start keeps each
   component's identity, so each region's forward model carries over to its refitted region
   without a matching step. Components that lose their points keep their last parameters.
2. Split (after Oudeyer et al.'s IAC, 2007): a region whose error has stopped falling
   (learning progress <= split_lp) and whose points a two-component mixture explains better
   than one (BIC lower by more than split_bic, with at least split_min_points points) is split
   in two along its principal axis; the child takes a free region slot and a copy of the
   parent's model, optimiser state and error history. At most one split per refit (the largest
   BIC gain), at most max_splits per run.
3. Every pool interaction gets the region of its point under the new mixture; the regions'
   buffers are rebuilt from the log of seen interactions, each in the order it was seen. When
   the labels do not change, the buffers are exactly those of frozen regions.

The small linear algebra (Cholesky factors, triangular inverses, the principal axis of a
d x d covariance, d <= 8) is written out in JAX ops rather than calling LAPACK: XLA's CPU LAPACK
kernels split a batch over the thread pool they run on and wait for it, which deadlocked the
exploration sharded over two CPU devices (jaxlib 0.10.2, `--cpu-devices 2`).

Points may carry padding dimensions (zeros) so that methods of different feature widths share
one program: a padded dimension holds every point and every mean at 0 with variance
reg_covar, which adds the same constant to every component's log-density; the BIC counts only
the run's `dim` true dimensions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from latent.clustering import ClusterParams

LOG_2PI = 1.8378770664093453


class RegionModel(NamedTuple):
    """What a run's regions are made of, for regions that adapt.

    points [N, d]: each pool interaction's point in the method's cluster space (the 3-D latent
      of LatentIM, scaled features otherwise; zero-padded to a common d).
    clusters: the run's mixture, [K] components padded to the explorer's region slots.
    active [K] bool: slots holding a component.
    dim: the number of true (unpadded) dimensions, for the BIC.
    adapt: False leaves the regions as they are (RandomIM: its labels are no mixture's).
    """

    points: jax.Array
    clusters: ClusterParams
    active: jax.Array
    dim: jax.Array
    adapt: jax.Array


def log_densities(params: ClusterParams, x):
    """log w_k + log N(x_n; mu_k, P_k^-1) for x [n, d] -> [n, K]."""
    y = jnp.einsum("nd,kde->nke", x, params.precisions_cholesky) - jnp.einsum(
        "kd,kde->ke", params.means, params.precisions_cholesky)[None]
    log_det = jnp.sum(jnp.log(jnp.diagonal(params.precisions_cholesky, axis1=-2, axis2=-1)),
                      axis=-1)
    return (params.log_weights + log_det - 0.5 * x.shape[-1] * LOG_2PI
            - 0.5 * jnp.sum(jnp.square(y), axis=-1))


def assign(params: ClusterParams, active, x):
    """Region of each point of x [n, d] among the active components -> int32 [n]
    (latent.clustering.assign's rule)."""
    score = jnp.where(active, log_densities(params, x), -jnp.inf)
    return jnp.argmax(score, axis=-1).astype(jnp.int32)


def cholesky(a):
    """Lower Cholesky factors of symmetric positive-definite a [..., d, d] (NaN where a is not
    positive definite, as LAPACK's), one column per loop step."""
    d = a.shape[-1]
    idx = jnp.arange(d)

    def column(j, low):
        row = jnp.where(idx < j, low[..., j, :], 0.0)  # [..., d]: L[j, :j]
        diag = jnp.sqrt(a[..., j, j] - jnp.sum(row * row, axis=-1))
        below = (a[..., :, j] - jnp.einsum("...ik,...k->...i", low, row)) / diag[..., None]
        col = jnp.where(idx > j, below, jnp.where(idx == j, diag[..., None], 0.0))
        return low.at[..., :, j].set(col)

    return jax.lax.fori_loop(0, d, column, jnp.zeros_like(a))


def lower_inverse(low):
    """Inverses of lower-triangular low [..., d, d], one row per loop step (forward
    substitution)."""
    d = low.shape[-1]
    idx = jnp.arange(d)

    def row(i, inv):
        coeff = jnp.where(idx < i, low[..., i, :], 0.0)  # [..., d]: L[i, :i]
        rest = (idx == i).astype(low.dtype) - jnp.einsum("...k,...kj->...j", coeff, inv)
        return inv.at[..., i, :].set(rest / low[..., i, i, None])

    return jax.lax.fori_loop(0, d, row, jnp.zeros_like(low))


def principal_axis(cov, iterations: int = 64):
    """(largest eigenvalue, its unit eigenvector) of a symmetric positive semi-definite cov
    [d, d] by power iteration from cov's column of largest variance; the vector's sign makes its
    largest-magnitude entry positive."""
    start = cov[:, jnp.argmax(jnp.diagonal(cov))]

    def body(_, v):
        w = cov @ v
        return w / jnp.maximum(jnp.linalg.norm(w), 1e-30)

    v = jax.lax.fori_loop(0, iterations, body, start / jnp.maximum(jnp.linalg.norm(start), 1e-30))
    v = v * jnp.where(v[jnp.argmax(jnp.abs(v))] < 0, -1.0, 1.0)
    return v @ cov @ v, v


def precision_cholesky(cov):
    """scikit-learn's precisions_cholesky_ of covariances [..., d, d]: the transposed inverse
    of their lower Cholesky factor (upper triangular)."""
    return jnp.swapaxes(lower_inverse(cholesky(cov)), -1, -2)


def covariances(params: ClusterParams):
    """(P P^T)^-1 with P the precisions' Cholesky factors (upper triangular): [K, d, d]."""
    inv = jnp.swapaxes(lower_inverse(jnp.swapaxes(params.precisions_cholesky, -1, -2)), -1, -2)
    return jnp.einsum("kde,kdf->kef", inv, inv)


def em_step(params: ClusterParams, active, x, weight, reg_covar: float):
    """One EM iteration of a full-covariance mixture on the points x [n, d] with weights
    [n] (0: not a point), over the active components. A component with fewer than 2 points'
    responsibility keeps its parameters. Returns (params, log-likelihood before the step)."""
    log_p = jnp.where(active, log_densities(params, x), -jnp.inf)
    norm = jax.scipy.special.logsumexp(log_p, axis=-1, keepdims=True)
    resp = jnp.exp(log_p - norm) * weight[:, None]
    nk = jnp.sum(resp, axis=0)
    safe = jnp.maximum(nk, 1e-12)
    means = resp.T @ x / safe[:, None]
    diff = x[None] - means[:, None]  # [K, n, d]
    cov = (jnp.einsum("nk,knd,kne->kde", resp, diff, diff) / safe[:, None, None]
           + reg_covar * jnp.eye(x.shape[-1], dtype=x.dtype))
    keep = active & (nk >= 2.0)
    total = jnp.sum(jnp.where(keep, nk, 0.0))
    # weights renormalised over the refitted components, keeping the others' share
    kept_share = jnp.sum(jnp.where(active & ~keep, jnp.exp(params.log_weights), 0.0))
    new_w = jnp.log(jnp.maximum(nk / jnp.maximum(total, 1e-12) * (1.0 - kept_share), 1e-30))
    new = ClusterParams(log_weights=jnp.where(keep, new_w, params.log_weights),
                        means=jnp.where(keep[:, None], means, params.means),
                        precisions_cholesky=jnp.where(keep[:, None, None],
                                                      precision_cholesky(cov),
                                                      params.precisions_cholesky))
    loglik = jnp.sum(weight * norm[:, 0])
    return new, loglik


def refit(params: ClusterParams, active, x, weight, iterations: int, reg_covar: float):
    """`iterations` EM steps warm-started from params."""
    def body(_, p):
        return em_step(p, active, x, weight, reg_covar)[0]

    return jax.lax.fori_loop(0, iterations, body, params)


def gaussian_loglik(x, weight, reg_covar: float):
    """Log-likelihood of the weighted points under their own maximum-likelihood Gaussian, with
    its (mean, covariance)."""
    n = jnp.maximum(jnp.sum(weight), 1e-12)
    mean = weight @ x / n
    diff = x - mean
    cov = (jnp.einsum("n,nd,ne->de", weight, diff, diff) / n
           + reg_covar * jnp.eye(x.shape[-1], dtype=x.dtype))
    one = ClusterParams(log_weights=jnp.zeros((1,), x.dtype), means=mean[None],
                        precisions_cholesky=precision_cholesky(cov)[None])
    return jnp.sum(weight * log_densities(one, x)[:, 0]), mean, cov


def split_gain(x, weight, dim, iterations: int, reg_covar: float):
    """BIC(one Gaussian) - BIC(two) of the weighted points (> 0: two explain them better), and
    the two components. The pair starts at mean +- sqrt(lambda) v on the principal axis
    (lambda, v) with the parent's covariance less that axis' variance, and takes `iterations`
    EM steps. dim: the true dimensions (parameters of a full Gaussian: dim + dim (dim + 1) / 2).
    """
    n = jnp.sum(weight)
    ll_one, mean, cov = gaussian_loglik(x, weight, reg_covar)
    top, v = principal_axis(cov)
    offset = jnp.sqrt(jnp.maximum(top, 0.0)) * v
    child_cov = cov - 0.75 * top * jnp.outer(v, v)
    pair = ClusterParams(log_weights=jnp.log(jnp.full((2,), 0.5, x.dtype)),
                         means=jnp.stack([mean + offset, mean - offset]),
                         precisions_cholesky=jnp.broadcast_to(precision_cholesky(child_cov),
                                                              (2,) + cov.shape))
    both = jnp.ones((2,), bool)
    pair = refit(pair, both, x, weight, iterations, reg_covar)
    _, ll_two = em_step(pair, both, x, weight, reg_covar)
    d = dim.astype(x.dtype)
    extra = d + d * (d + 1) / 2 + 1  # the second component's mean, covariance and weight
    gain = 2.0 * (ll_two - ll_one) - extra * jnp.log(jnp.maximum(n, 1.0))
    return gain, pair


class SplitChoice(NamedTuple):
    region: jax.Array  # the region split (-1: none)
    slot: jax.Array  # the child's slot
    gain: jax.Array  # its BIC gain (nan: none)
    clusters: ClusterParams
    active: jax.Array


def choose_split(params: ClusterParams, active, x, weight, labels, eligible, dim,
                 iterations: int, reg_covar: float, min_gain: float) -> SplitChoice:
    """The split of the eligible region with the largest BIC gain above min_gain, if any and if
    a slot is free: the parent's component becomes one child, the free slot the other, the
    parent's weight shared by the pair's."""
    n_slots = active.shape[0]

    def gain_of(r):
        return split_gain(x, weight * (labels == r), dim, iterations, reg_covar)

    gains, pairs = jax.vmap(gain_of)(jnp.arange(n_slots))
    gains = jnp.where(eligible & active, gains, -jnp.inf)
    best = jnp.argmax(gains).astype(jnp.int32)
    free = ~active
    slot = jnp.argmax(free).astype(jnp.int32)
    do = (gains[best] > min_gain) & jnp.any(free)
    pair = jax.tree.map(lambda a: a[best], pairs)
    w_parent = params.log_weights[best]

    def put(leaf, child, at):
        return jnp.asarray(leaf).at[at].set(child)

    split = ClusterParams(
        log_weights=put(put(params.log_weights, w_parent + pair.log_weights[0], best),
                        w_parent + pair.log_weights[1], slot),
        means=put(put(params.means, pair.means[0], best), pair.means[1], slot),
        precisions_cholesky=put(put(params.precisions_cholesky, pair.precisions_cholesky[0],
                                    best), pair.precisions_cholesky[1], slot))
    clusters = jax.tree.map(lambda a, b: jnp.where(do, a, b), split, params)
    return SplitChoice(region=jnp.where(do, best, -1), slot=slot,
                       gain=jnp.where(do, gains[best], jnp.nan),
                       clusters=clusters, active=jnp.where(do, active.at[slot].set(True),
                                                           active))


def buffers_from_log(log, log_count, labels, n_slots: int, cap: int):
    """Each region's buffer [K, cap] and count [K]: the logged rows log[:log_count] whose label
    is the region's, in log order (stable compaction)."""
    logged = jnp.arange(log.shape[0]) < log_count
    lab = labels[log]

    def one(r):
        mine = logged & (lab == r)
        pos = jnp.where(mine, jnp.cumsum(mine) - 1, cap)
        return (jnp.zeros((cap,), jnp.int32).at[pos].set(log, mode="drop"),
                jnp.sum(mine).astype(jnp.int32))

    return jax.vmap(one)(jnp.arange(n_slots))
