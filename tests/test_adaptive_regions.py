"""Regions that adapt during exploration (ExplorationConfig.regions_mode = "adaptive")."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from im import region_adaptation as ra
from im.exploration import evaluation_rows, make_explorer, region_model
from im.synthetic import IN_DIM as IN
from im.synthetic import OUT_DIM as OUT
from im.synthetic import TOY_CONFIG, TOY_REGIONS
from latent.clustering import ClusterConfig, ClusterParams, fit_clusters
from latent.clustering import assign as sk_assign

# blob centres, one per toy region, far apart in 2-D; region 0 is two blobs in the bimodal pool
CENTRES = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
SECOND = np.array([20.0, 20.0])  # region 0's second blob in the bimodal pool


def gaussian_params(points, labels, k):
    """Each region's moment-matched Gaussian (weights by size), as ClusterParams."""
    means = np.stack([points[labels == r].mean(axis=0) for r in range(k)])
    covs = np.stack([np.cov(points[labels == r].T) + 1e-6 * np.eye(points.shape[1])
                     for r in range(k)])
    w = np.bincount(labels, minlength=k) / len(labels)
    return ClusterParams(np.log(w).astype(np.float32), means.astype(np.float32),
                         np.asarray(ra.precision_cholesky(jnp.asarray(covs, jnp.float32))))


def blob_points(region, bimodal: bool, seed: int = 0):
    rng = np.random.default_rng(seed)
    region = np.asarray(region)
    points = CENTRES[region] + rng.normal(scale=0.5, size=(len(region), 2))
    if bimodal:  # every other row of region 0 in a second blob
        second = (region == 0) & (np.arange(len(region)) % 2 == 1)
        points[second] = SECOND + rng.normal(scale=0.5, size=(second.sum(), 2))
    return points.astype(np.float32)


def test_em_step_is_scikit_learns():
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(c, s, (150, 2)) for c, s in
                        (((0, 0), 1.0), ((4, 1), 0.7), ((1, 5), 1.5))])
    means0 = np.array([[0.5, 0.5], [3.0, 0.0], [0.0, 4.0]])
    covs0 = np.stack([np.eye(2) * s for s in (1.0, 2.0, 0.5)])
    w0 = np.array([0.2, 0.3, 0.5])
    gm = GaussianMixture(3, max_iter=1, weights_init=w0, means_init=means0,
                         precisions_init=np.linalg.inv(covs0), reg_covar=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gm.fit(x)
    p0 = ClusterParams(jnp.log(jnp.asarray(w0, jnp.float32)), jnp.asarray(means0, jnp.float32),
                       ra.precision_cholesky(jnp.asarray(covs0, jnp.float32)))
    # jitted, as the exploration runs it: one program (eagerly, each operation compiles alone)
    p1, _ = jax.jit(ra.em_step, static_argnums=4)(p0, jnp.ones(3, bool),
                                                  jnp.asarray(x, jnp.float32),
                                                  jnp.ones(len(x), jnp.float32), 1e-6)
    np.testing.assert_allclose(np.exp(p1.log_weights), gm.weights_, rtol=1e-4)
    np.testing.assert_allclose(p1.means, gm.means_, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ra.covariances(p1), gm.covariances_, rtol=1e-3, atol=1e-5)
    # and the assignment rule is latent.clustering's
    np.testing.assert_array_equal(ra.assign(p1, jnp.ones(3, bool), jnp.asarray(x, jnp.float32)),
                                  sk_assign(p1, jnp.asarray(x, jnp.float32)))


@pytest.mark.slow  # about 5 s of compiles
def test_split_gain_bimodal_and_unimodal():
    rng = np.random.default_rng(1)
    one = rng.normal(0, 1, (300, 2)).astype(np.float32)
    two = np.concatenate([rng.normal(-4, 1, (150, 2)), rng.normal(4, 1, (150, 2))]
                         ).astype(np.float32)
    w = jnp.ones(300, jnp.float32)
    gain_one, _ = ra.split_gain(jnp.asarray(one), w, jnp.asarray(2), 10, 1e-6)
    gain_two, pair = ra.split_gain(jnp.asarray(two), w, jnp.asarray(2), 10, 1e-6)
    assert float(gain_one) < 0 < 100 < float(gain_two)
    np.testing.assert_allclose(np.sort(np.asarray(pair.means)[:, 0]), [-4, 4], atol=0.3)
    # a padded (all-zero) dimension changes no gain: its log-density is the same constant
    pad = lambda a: jnp.concatenate([jnp.asarray(a), jnp.zeros((300, 1))], axis=1)  # noqa: E731
    assert float(ra.split_gain(pad(two), w, jnp.asarray(2), 10, 1e-6)[0]) == pytest.approx(
        float(gain_two), rel=1e-3)


@pytest.mark.slow  # about 7 s of compiles
def test_choose_split_splits_the_bimodal_region_only():
    region = np.repeat(np.arange(TOY_REGIONS), 100)
    points = blob_points(region, bimodal=True)
    params = gaussian_params(points, region, TOY_REGIONS)
    pad = lambda a, v: np.concatenate([a, np.full((2,) + a.shape[1:], v, a.dtype)])  # noqa
    params = ClusterParams(pad(params.log_weights, -np.inf), pad(params.means, 0.0),
                           pad(params.precisions_cholesky, 0.0) + np.eye(2, dtype=np.float32)
                           * np.r_[np.zeros(TOY_REGIONS), np.ones(2)][:, None, None])
    active = jnp.arange(TOY_REGIONS + 2) < TOY_REGIONS
    x, w = jnp.asarray(points), jnp.ones(len(points), jnp.float32)
    labels = ra.assign(params, active, x)
    np.testing.assert_array_equal(labels, region)
    every = jnp.ones(TOY_REGIONS + 2, bool)
    choice = ra.choose_split(params, active, x, w, labels, every, jnp.asarray(2), 10, 1e-6,
                             10.0)
    assert int(choice.region) == 0 and int(choice.slot) == TOY_REGIONS
    new = np.asarray(ra.assign(choice.clusters, choice.active, x))
    blob2 = (region == 0) & (np.arange(len(region)) % 2 == 1)
    # the two blobs of region 0 now lie in two regions; no other row moved
    assert len(set(new[blob2])) == 1 and len(set(new[(region == 0) & ~blob2])) == 1
    assert new[blob2][0] != new[(region == 0) & ~blob2][0]
    np.testing.assert_array_equal(new[region != 0], region[region != 0])
    # without region 0 among the eligible, nothing splits: the unimodal regions' gains are low
    no_zero = every.at[0].set(False)
    none = ra.choose_split(params, active, x, w, labels, no_zero, jnp.asarray(2), 10, 1e-6,
                           10.0)
    assert int(none.region) == -1 and np.array_equal(none.active, active)


def test_buffers_from_log_keep_the_order_seen():
    log = jnp.array([5, 2, 7, 1, 0, 0], jnp.int32)  # 4 logged, then unused slots
    labels = jnp.array([0, 1, 1, 0, 0, 2, 0, 1], jnp.int32)
    buf, count = ra.buffers_from_log(log, 4, labels, 3, 6)
    np.testing.assert_array_equal(count, [0, 3, 1])
    np.testing.assert_array_equal(buf[1, :3], [2, 7, 1])
    np.testing.assert_array_equal(buf[2, :1], [5])


@pytest.mark.parametrize("change, message", [
    (dict(regions_mode="sometimes"), "regions_mode"),
    (dict(regions_mode="adaptive", refit_period=0), "refit_period"),
    (dict(regions_mode="adaptive", refit_period=12), "refit_period"),
    (dict(refit_iterations=0), "refit_iterations"),
    (dict(max_splits=-1), "max_splits"),
    (dict(split_min_points=0), "split_min_points"),
    (dict(split_bic=float("nan")), "split_bic"),
    (dict(split_lp=float("nan")), "split_lp"),
    (dict(refit_reg_covar=0.0), "refit_reg_covar"),
])
def test_bad_settings_are_one_line_errors(change, message):
    with pytest.raises(ValueError, match=message) as e:
        dataclasses.replace(TOY_CONFIG, **change)  # 12 steps
    assert "\n" not in str(e.value)


def test_adaptive_regions_need_their_region_model(toy_pool):
    cfg = dataclasses.replace(TOY_CONFIG, regions_mode="adaptive", refit_period=4)
    with pytest.raises(ValueError, match="RegionModel"):
        make_explorer(cfg, IN, OUT).init(jax.random.key(0), *toy_pool)


def toy_run(cfg, pool, points, params, key=3):
    x, y, region, test = pool
    rows = jnp.asarray(evaluation_rows(np.asarray(test)[None])[0])
    model = None
    if cfg.adaptive_regions:
        model = jax.tree.map(jnp.asarray, region_model(points, params, cfg.region_slots))
    return jax.jit(make_explorer(cfg, IN, OUT).run)(jax.random.key(key), x, y, region, test,
                                                    test_rows=rows, regions=model)


@pytest.mark.slow  # about 25 s: two explorations compiled
def test_refit_that_finds_the_same_components_is_bit_identical_to_frozen(toy_pool):
    x, y, region, test = toy_pool
    points = blob_points(region, bimodal=False)
    params = fit_clusters(points, ClusterConfig(n_regions=TOY_REGIONS), seed=0)
    labels = np.asarray(sk_assign(params, points))
    # the GMM found the blobs (in its own numbering): use its labels as the regions
    assert len({(a, b) for a, b in zip(labels, np.asarray(region), strict=True)}) == TOY_REGIONS
    pool = (x, y, jnp.asarray(labels), test)
    adaptive = dataclasses.replace(TOY_CONFIG, regions_mode="adaptive", refit_period=4)
    _, frozen, i_frozen = toy_run(TOY_CONFIG, pool, points, params)
    state, adapted, i_adapted = toy_run(adaptive, pool, points, params)
    assert np.all(np.asarray(adapted.split) == -1)
    assert np.all(np.asarray(adapted.relabelled) == 0)
    assert int(state.regions.splits) == 0
    for f in ("mse", "region", "lp", "error", "n_used"):
        np.testing.assert_array_equal(np.asarray(getattr(frozen, f)),
                                      np.asarray(getattr(adapted, f))[..., :TOY_REGIONS]
                                      if f in ("lp", "error") else
                                      np.asarray(getattr(adapted, f)), err_msg=f)
    assert float(i_frozen) == float(i_adapted)


@pytest.mark.slow  # about 15 s
def test_a_bimodal_region_splits_and_unimodal_ones_do_not(toy_pool):
    x, y, region, test = toy_pool
    points = blob_points(region, bimodal=True)
    params = gaussian_params(points, np.asarray(region), TOY_REGIONS)
    # a period that does not divide the 12 steps: the last period's extra steps are no-ops
    cfg = dataclasses.replace(TOY_CONFIG, regions_mode="adaptive", refit_period=5,
                              max_splits=3, split_min_points=8, split_lp=np.inf)
    state, rec, _ = toy_run(cfg, toy_pool, points, params)
    assert rec.mse.shape == (cfg.steps,)
    assert int(jnp.sum(state.count)) == int(state.regions.log_count)
    assert int(state.regions.log_count) == TOY_REGIONS * cfg.initial_samples + cfg.steps * cfg.k
    split = np.asarray(rec.split)
    assert split[cfg.refit_period] == 0  # the first refit splits region 0
    assert np.flatnonzero(split >= 0).tolist() == [cfg.refit_period]  # and nothing else
    labels = np.asarray(state.regions.labels)
    blob2 = (np.asarray(region) == 0) & (np.arange(len(labels)) % 2 == 1)
    blob1 = (np.asarray(region) == 0) & ~blob2
    # each blob is one region: one keeps the parent's slot, the other takes the free one
    # (which is which follows the principal axis' sign convention)
    assert {frozenset(labels[blob1]), frozenset(labels[blob2])} == {frozenset({0}),
                                                                    frozenset({TOY_REGIONS})}
    np.testing.assert_array_equal(labels[np.asarray(region) != 0],
                                  np.asarray(region)[np.asarray(region) != 0])
    # the child has data and buffers that hold exactly its seen rows
    seen = np.asarray(state.seen)
    assert int(state.count[TOY_REGIONS]) == int((seen & (labels == TOY_REGIONS)).sum()) > 0
    assert int(jnp.sum(state.count)) == int(seen.sum())
    sizes = np.asarray(rec.sizes)
    assert sizes[cfg.refit_period - 1, TOY_REGIONS] == 0 < sizes[cfg.refit_period, TOY_REGIONS]


def test_small_linear_algebra_matches_lapack():
    """The refit's Cholesky factors, triangular inverses, covariances and principal axes (JAX
    ops, no LAPACK call) against numpy's LAPACK, on well-conditioned d x d covariances."""
    # jitted, as the exploration runs them: one program a shape (eagerly, every call traces
    # its loop again and runs it operation by operation)
    cholesky, lower_inverse, precision_cholesky, covariances, principal_axis = (
        jax.jit(f) for f in (ra.cholesky, ra.lower_inverse, ra.precision_cholesky,
                             ra.covariances, ra.principal_axis))
    rng = np.random.default_rng(5)
    for d in (1, 3, 8):
        a = rng.normal(size=(6, d, d))
        cov = (a @ np.swapaxes(a, -1, -2) / d + 0.1 * np.eye(d)).astype(np.float32)
        low = np.asarray(cholesky(jnp.asarray(cov)))
        np.testing.assert_allclose(low, np.linalg.cholesky(cov.astype(np.float64)), rtol=1e-4,
                                   atol=1e-5)
        np.testing.assert_allclose(np.asarray(lower_inverse(jnp.asarray(low))),
                                   np.linalg.inv(low.astype(np.float64)), rtol=1e-4, atol=1e-4)
        pc = precision_cholesky(jnp.asarray(cov))
        assert np.allclose(np.tril(np.asarray(pc), -1), 0.0)  # upper triangular, as sklearn's
        params = ClusterParams(jnp.zeros(6), jnp.zeros((6, d)), pc)
        np.testing.assert_allclose(np.asarray(covariances(params)), cov, rtol=1e-4, atol=1e-5)
        for c in cov:
            lam, vec = np.linalg.eigh(c.astype(np.float64))
            if d > 1 and lam[-2] > 0.9 * lam[-1]:
                continue  # no clear principal axis: power iteration converges slowly
            top, v = (np.asarray(t) for t in principal_axis(jnp.asarray(c)))
            np.testing.assert_allclose(top, lam[-1], rtol=1e-4)
            np.testing.assert_allclose(np.abs(v @ vec[:, -1]), 1.0, atol=1e-4)
    assert np.isnan(np.asarray(cholesky(jnp.asarray([[1.0, 2.0], [2.0, 1.0]])))).any()
