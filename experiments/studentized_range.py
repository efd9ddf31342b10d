"""The studentized range distribution's survival function, vectorised over q, k and df.

Tukey's HSD and the Games-Howell test take their p-values from it. scipy's
`studentized_range.sf` integrates a double integral per value with adaptive quadrature (about
10-20 ms each on a 2-core CPU); the per-step tests need tens of thousands. Here both integrals
are fixed quadrature rules, so one array call does them all:

    sf(q; k, df) = P(Q > q) = integral over s of  g_df(s) * R_k(q s)

where s = sqrt(chi2_df / df) has density g_df and R_k(w) = P(range of k standard normals > w)
= k * integral over z of phi(z) * [Phi(z)^(k-1) - (Phi(z) - Phi(z - w))^(k-1)].

- R_k depends on w alone: it is computed once per k at Chebyshev nodes on [0, W_MAX] (z by
  composite Gauss-Legendre, the bracket in log space so that the far tail keeps its relative
  accuracy) and kept as a Chebyshev interpolant of log R_k. Past W_MAX, R_k < k^2 erfc(8) / 2,
  below 1e-25 for k <= 100, and is taken as 0.
- the s-integral runs over t = log s, where g's log-density is df t - df (e^(2t) - 1) / 2 up to
  a constant: a Gumbel-like bump for small df, a Gaussian of width 1/sqrt(2 df) for large. Its
  interval is cut where that falls 40 below its peak (a mass of e^-40 left out), and split into
  equal panels of Gauss-Legendre nodes. The weights are divided by the rule's own integral of
  the density (1 to about 1e-15), so no normalising constant (a difference of terms of order
  df log df) enters.
Accuracy (tests/test_studentized_range.py): for k = 2, where sf is a two-sided t-test's p,
1e-9 relative down to p = 1e-10 and 1e-18 absolute below, for df from 1 to 1e7 (Welch's df
of two groups of at least 2 values is at least 1); against
scipy's integral within 1e-12 absolute or 1e-9 relative for df up to 1e3 (beyond, scipy's own
absolute error, near its epsabs, is the larger). A rule of five times the s-nodes changes the
values by at most 2e-11 relative for df >= 2 (k <= 20).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy import special

W_MAX = 16.0  # R_k(w) for w beyond: below 1e-25 (k <= 100), taken as 0
K_MAX = 100
CHEB_DEGREE = 120
Z_RANGE = (-9.0, 9.0 + W_MAX / 2)  # phi(z) Phi(z - w) peaks at z = w / 2, width 1/sqrt(2)
Z_PANELS, Z_NODES = 26, 12
T_PANELS, T_NODES = 32, 10
# below df = 2 the density's left tail, e^(df t), spans tens of units of t: four times the panels
SMALL_DF, SMALL_DF_PANELS = 2.0, 128
T_DEPTH = 40.0  # log-density drop where the s-integral is cut


def _composite_gauss_legendre(lo, hi, panels: int, nodes: int):
    """Nodes and weights [..., panels * nodes] on [lo, hi] (arrays of the same shape)."""
    x0, w0 = np.polynomial.legendre.leggauss(nodes)
    lo, hi = np.asarray(lo, float)[..., None], np.asarray(hi, float)[..., None]
    edges = lo + (hi - lo) * np.linspace(0.0, 1.0, panels + 1)
    a, b = edges[..., :-1, None], edges[..., 1:, None]
    x = (a + b) / 2 + (b - a) / 2 * x0
    w = (b - a) / 2 * w0 * np.ones_like(x)
    return x.reshape(*x.shape[:-2], -1), w.reshape(*w.shape[:-2], -1)


def range_sf_direct(w, k: int) -> np.ndarray:
    """R_k(w) = P(range of k standard normals > w) by quadrature over z (any w >= 0)."""
    w = np.asarray(w, float)
    z, wz = _composite_gauss_legendre(*Z_RANGE, Z_PANELS, Z_NODES)
    log_b = special.log_ndtr(z)
    log_a = special.log_ndtr(z - w[..., None])
    ratio = np.exp(np.minimum(log_a - log_b, 0.0))  # Phi(z - w) / Phi(z), in [0, 1]
    with np.errstate(divide="ignore"):  # ratio 1 (w = 0): log1p(-1) = -inf, expm1 -> -1
        bracket = np.exp((k - 1) * log_b) * -np.expm1((k - 1) * np.log1p(-ratio))
    weights = wz * np.exp(-z ** 2 / 2) / np.sqrt(2 * np.pi)
    return np.clip(k * (bracket @ weights), 0.0, 1.0)


@functools.cache
def _log_range_sf(k: int) -> np.polynomial.Chebyshev:
    """log R_k as a Chebyshev interpolant on [0, W_MAX]."""
    return np.polynomial.Chebyshev.interpolate(
        lambda w: np.log(np.maximum(range_sf_direct(w, k), 1e-300)), CHEB_DEGREE,
        domain=[0.0, W_MAX])


def range_sf(w, k: int) -> np.ndarray:
    """R_k(w) from the interpolant: 1 at w <= 0, 0 past W_MAX."""
    w = np.asarray(w, float)
    inside = np.clip(w, 0.0, W_MAX)
    out = np.exp(np.minimum(_log_range_sf(k)(inside), 0.0))
    return np.where(w <= 0, 1.0, np.where(w > W_MAX, 0.0, out))


def _t_interval(df: np.ndarray):
    """[lo, hi] in t = log s where df t - df (e^(2t) - 1) / 2 = -T_DEPTH (bisection)."""
    def inside(t):
        return df * t - df * np.expm1(2 * t) / 2 + T_DEPTH > 0

    ends = []
    for left in (True, False):
        root = np.sqrt(T_DEPTH / df)
        a = -T_DEPTH / df - 1.0 - root if left else np.zeros_like(df)
        b = np.zeros_like(df) if left else 0.5 * np.log1p(2 * T_DEPTH / df + 2 * root) + 1.0
        # a outside, b inside (left); a inside, b outside (right)
        for _ in range(60):
            mid = (a + b) / 2
            keep = inside(mid)
            if left:
                a, b = np.where(keep, a, mid), np.where(keep, mid, b)
            else:
                a, b = np.where(keep, mid, a), np.where(keep, b, mid)
        ends.append((a + b) / 2)
    return ends


def sf(q, k, df, chunk: int = 4096) -> np.ndarray:
    """P(Q > q) for the studentized range Q of k groups with df degrees of freedom.

    Args:
        q: statistics (any shape; q <= 0 gives 1, inf gives 0, NaN stays NaN).
        k: number of groups, integers in [2, K_MAX] (broadcast with q).
        df: degrees of freedom > 0, any real (Welch's are not integers); inf: the range of k
            normals itself.
        chunk: values computed at once (memory: chunk x T_PANELS x T_NODES doubles).
    Returns an array of q's broadcast shape, in [0, 1].
    """
    q, k, df = np.broadcast_arrays(np.asarray(q, float), np.asarray(k), np.asarray(df, float))
    if k.size and (not np.all(k == np.round(k)) or k.min() < 2 or k.max() > K_MAX):
        raise ValueError(f"k must be integers in [2, {K_MAX}], got {np.unique(k)[:5]}")
    if np.any(~(df > 0)):
        raise ValueError(f"df must be > 0, got {df[~(df > 0)][:5]}")
    shape = q.shape
    q, k, df = q.ravel(), k.ravel().astype(int), df.ravel()
    out = np.full(q.shape, np.nan)
    out[q <= 0] = 1.0
    out[np.isposinf(q)] = 0.0
    todo = np.isfinite(q) & (q > 0)
    exact_s = todo & np.isposinf(df)
    for kk in np.unique(k[exact_s]):
        sel = exact_s & (k == kk)
        out[sel] = range_sf(q[sel], int(kk))
    todo &= ~exact_s
    groups = [(kk, small) for kk in np.unique(k[todo]) for small in (False, True)]
    for kk, small in groups:
        idx = np.flatnonzero(todo & (k == kk) & ((df < SMALL_DF) == small))
        panels = SMALL_DF_PANELS if small else T_PANELS
        for start in range(0, len(idx), chunk):
            part = idx[start:start + chunk]
            nu = df[part]
            t, wt = _composite_gauss_legendre(*_t_interval(nu), panels, T_NODES)
            density = wt * np.exp(nu[:, None] * (t - np.expm1(2 * t) / 2))
            r = range_sf(q[part, None] * np.exp(t), int(kk))
            out[part] = (density * r).sum(axis=-1) / density.sum(axis=-1)
    return np.clip(out, 0.0, 1.0).reshape(shape)
