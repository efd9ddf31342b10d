"""Clustering, the five region methods and the region report, on a tiny synthetic pool."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from latent import clustering, regions, report
from latent.clustering import ClusterConfig
from latent.regions import RegionConfig, RegionConfigs
from latent.triplet import TripletConfig
from mjx_sim import devices

N, K, B = 600, 4, 200
CFGS = RegionConfigs(region=RegionConfig(bootstrap_size=B),
                     triplet=TripletConfig(epochs=20, batch_size=50),
                     cluster=ClusterConfig(n_regions=K))
METHODS = list(regions.METHODS)
FEATURE_DIMS = {"latent": 3, "object": 8, "action": 5, "outcome": 5}


def synthetic_pool(n, seed=0):
    """Codes [n, 8], actions (r_path, phi_path, one-hot gripper) [n, 5], outcomes [n, 5]."""
    rng = np.random.default_rng(seed)
    codes = rng.normal(size=(n, 8)).astype(np.float32)
    grip = rng.integers(0, 3, n)
    actions = np.concatenate([rng.uniform(0.26, 0.31, (n, 1)), rng.uniform(0, 2 * np.pi, (n, 1)),
                              np.eye(3)[grip]], axis=1).astype(np.float32)
    lifted = (grip > 0) & (rng.uniform(size=n) < 0.4)
    dyaw = rng.normal(0, 0.3, n)
    outcomes = np.stack([rng.normal(0, 0.1, n), rng.normal(0, 0.1, n),
                         np.where(lifted, 0.25, 0.0) + rng.normal(0, 0.01, n),
                         np.sin(dyaw), np.cos(dyaw)], axis=1).astype(np.float32)
    ann = report.Annotations(object_type=rng.integers(0, 3, n), gripper=grip, lifted=lifted)
    return (codes, actions, outcomes), ann


@pytest.fixture(scope="module")
def pool():
    return synthetic_pool(N)[0]


@pytest.fixture(scope="module")
def keys():
    return jax.random.split(jax.random.key(7), 2)


@pytest.fixture(scope="module")
def batch(pool, keys):
    """Two runs of every method: method -> (labels [2, N], RegionFit)."""
    return {m: regions.form_regions_batch(keys, m, *pool, CFGS) for m in METHODS}


# ---------------------------------------------------------------------------------------------
# region methods


@pytest.mark.parametrize("method", METHODS)
def test_shapes_and_one_region_each(batch, method):
    labels, fit = batch[method]
    assert labels.shape == (2, N) and labels.dtype == np.int32
    assert labels.min() >= 0 and labels.max() < K  # every interaction: exactly one valid region
    for r in range(2):
        assert np.bincount(labels[r], minlength=K).sum() == N
    assert fit.bootstrap.shape == (2, B) and fit.method == method
    for r in range(2):
        boot = np.asarray(fit.bootstrap[r])
        assert len(np.unique(boot)) == B and boot.min() >= 0 and boot.max() < N
    if method in FEATURE_DIMS:
        assert fit.clusters.means.shape == (2, K, FEATURE_DIMS[method])
        assert fit.clusters.precisions_cholesky.shape == (2, K, FEATURE_DIMS[method],
                                                          FEATURE_DIMS[method])
    else:
        assert fit.clusters is None and fit.embedding is None
    np.testing.assert_array_equal(fit.refits, [0, 0])


def test_latent_trains_one_vae_per_run(batch):
    fit = batch["latent"][1]
    losses = np.asarray(fit.embedding.losses)
    assert losses.shape == (2, CFGS.triplet.epochs)
    assert (losses[:, -3:].mean(1) < losses[:, 0]).all()  # each run's VAE learnt
    assert not np.allclose(losses[0], losses[1])


@pytest.mark.parametrize("method", METHODS)
def test_same_key_same_labels_other_key_other_labels(batch, pool, keys, method):
    labels, fit = batch[method]
    again, fit2 = regions.form_regions_batch(keys, method, *pool, CFGS)
    np.testing.assert_array_equal(again, labels)
    np.testing.assert_array_equal(fit2.bootstrap, fit.bootstrap)
    assert adjusted_rand_score(labels[0], labels[1]) < 0.99  # runs 0 and 1: other keys


def test_methods_of_one_run_share_the_bootstrap(batch):
    boot = np.asarray(batch["latent"][1].bootstrap)
    for m in METHODS:
        np.testing.assert_array_equal(batch[m][1].bootstrap, boot)


@pytest.mark.parametrize("method", ["object", "random"])
def test_single_run_is_a_batch_of_one(pool, keys, method):
    labels, fit = regions.form_regions(keys[0], method, *pool, CFGS)
    ref, ref_fit = regions.form_regions_batch(keys[:1], method, *pool, CFGS)
    assert labels.shape == (N,)
    np.testing.assert_array_equal(labels, ref[0])
    np.testing.assert_array_equal(fit.bootstrap, ref_fit.bootstrap[0])
    raw = jax.random.key_data(keys[0])  # raw uint32 key data works too
    np.testing.assert_array_equal(regions.form_regions(raw, method, *pool, CFGS)[0], labels)


@pytest.mark.parametrize("method", METHODS)
def test_fit_reproduces_labels(batch, pool, method):
    labels, fit = batch[method]
    for r in range(2):
        np.testing.assert_array_equal(
            regions.apply_regions(regions.unstack(fit, r), *pool, CFGS), labels[r])


@pytest.mark.parametrize("method", [m for m in METHODS if m != "random"])
def test_batched_labels_equal_run_by_run(batch, pool, method):
    _, fit = batch[method]
    # each run its own points: run 0 the pool's first 40 rows, run 1 the next 40
    points = [np.stack([a[:40], a[40:80]]) for a in pool]
    got = regions.apply_regions_batch(fit, *points, CFGS)
    for r in range(2):
        np.testing.assert_array_equal(
            got[r], regions.apply_regions(regions.unstack(fit, r),
                                          *(p[r] for p in points), CFGS))
    with pytest.raises(ValueError, match=r"\[R, n, d\]"):
        regions.apply_regions_batch(fit, *(p[0] for p in points), CFGS)
    with pytest.raises(ValueError, match="RandomIM"):
        regions.apply_regions_batch(batch["random"][1], *points, CFGS)


def test_stored_embeddings_are_reused_for_other_clusterings_and_fewer_runs(batch, pool, keys,
                                                                          monkeypatch):
    """With an embeddings store, another region count of the same runs (or a subset of them)
    trains no VAE and gets the labels a fresh fit gives; another pool trains again."""
    other = dataclasses.replace(CFGS, cluster=ClusterConfig(n_regions=K + 1))
    fresh = regions.form_regions_batch(keys, "latent", *pool, other)[0]
    store = {}
    regions.form_regions_batch(keys, "latent", *pool, CFGS, store)
    trained = regions._programs

    def no_training(key, cfgs):
        def refuse(*args):
            raise AssertionError("trained a stored embedding again")
        return refuse, trained(key, cfgs)[1]

    monkeypatch.setattr(regions, "_programs", no_training)
    np.testing.assert_array_equal(
        regions.form_regions_batch(keys, "latent", *pool, other, store)[0], fresh)
    np.testing.assert_array_equal(
        regions.form_regions_batch(keys[:1], "latent", *pool, other, store)[0], fresh[:1])
    moved = (pool[0] + 0.01,) + tuple(pool[1:])
    with pytest.raises(AssertionError, match="again"):
        regions.form_regions_batch(keys, "latent", *moved, other, store)


def test_a_collapsed_encoder_is_retrained_alone(batch, pool, keys, monkeypatch):
    """Run 0's encoder 'collapses' once: it alone is retrained from a new key; run 1 is as it was.
    """
    calls = []
    real = regions._collapsed

    def fake(z_boot, cfgs):
        calls.append(None)
        return len(calls) == 1 or real(z_boot, cfgs)  # the first check (run 0, attempt 0)

    monkeypatch.setattr(regions, "_collapsed", fake)
    labels, fit = regions.form_regions_batch(keys, "latent", *pool, CFGS)
    np.testing.assert_array_equal(fit.refits, [1, 0])
    np.testing.assert_array_equal(labels[1], batch["latent"][0][1])
    assert not np.array_equal(fit.embedding.losses[0], batch["latent"][1].embedding.losses[0])
    np.testing.assert_array_equal(fit.embedding.losses[1], batch["latent"][1].embedding.losses[1])


def test_an_encoder_that_keeps_collapsing_fails_clearly(pool, keys):
    import dataclasses

    cfgs = dataclasses.replace(CFGS, region=RegionConfig(bootstrap_size=B, collapse_std=1e9,
                                                         max_refits=1))
    with pytest.raises(ValueError, match=r"LatentIM: the encoder of runs \[0, 1\] collapsed"):
        regions.form_regions_batch(keys, "latent", *pool, cfgs)


def test_embed_points(batch, pool):
    z = regions.embed_points(regions.unstack(batch["latent"][1], 0), *pool, CFGS)
    assert z.shape == (N, 3) and np.isfinite(z).all()
    x = regions.embed_points(regions.unstack(batch["action"][1], 0), *pool, CFGS)
    boot = np.asarray(batch["action"][1].bootstrap[0])
    assert x.shape == (N, 5)
    np.testing.assert_allclose(x[boot].min(0), 0, atol=1e-6)  # scaled on the bootstrap
    np.testing.assert_allclose(x[boot][:, :2].max(0), 1, atol=1e-6)
    assert regions.embed_points(regions.unstack(batch["random"][1], 0), *pool, CFGS) is None


def test_random_labels_are_uniform():
    n = 20000
    zeros5 = np.zeros((n, 5), np.float32)
    labels, _ = regions.form_regions_batch(jax.random.split(jax.random.key(3), 3), "RandomIM",
                                           np.zeros((n, 8), np.float32), zeros5, zeros5, CFGS)
    for lab in labels:
        counts = np.bincount(lab, minlength=K)
        chi2 = ((counts - n / K) ** 2 / (n / K)).sum()
        assert chi2 < 16.27, counts  # chi-square, 3 dof, p = 0.001
    assert (labels[0] != labels[1]).mean() > 0.7  # independent runs: ~3/4 disagree


def test_run_counts_up_to_cheap_runs_share_the_draws_and_assignment_programs(pool, batch):
    """The draws, the region assignment and the feature methods' scalers run padded to at
    least CHEAP_RUNS runs, so that run counts in different buckets (the paper's 40, 30 and
    10; here 40 and 24) share one program each; the labels of a run do not depend on it."""
    keys = jax.random.split(jax.random.key(7), 40)
    # ObjectIM: a fixed (not learnt) embedding, so its runs' regions are those of their keys
    scalers = regions._programs("object", CFGS)[0]
    before = (regions._draw._cache_size(), regions._assign_batch._cache_size(),
              regions._random_labels._cache_size(), scalers._cache_size())
    labels = {n: regions.form_regions_batch(keys[:n], "object", *pool, CFGS)[0]
              for n in (40, 24)}
    random = {n: regions.form_regions_batch(keys[:n], "random", *pool, CFGS)[0]
              for n in (40, 24)}
    after = (regions._draw._cache_size(), regions._assign_batch._cache_size(),
             regions._random_labels._cache_size(), scalers._cache_size())
    # at most one new program each (none where the batch fixture compiled it already)
    assert all(a - b <= 1 for a, b in zip(after, before, strict=True)), (before, after)
    # two buckets, neither the batch fixture's (2 runs), one program each
    assert len({devices.bucket(n, 8) for n in (40, 24, 2)}) == 3
    np.testing.assert_array_equal(labels[24], labels[40][:24])
    np.testing.assert_array_equal(random[24], random[40][:24])
    np.testing.assert_array_equal(labels[40][:2], batch["object"][0])


def test_a_fit_compiled_ahead_then_trains_without_compiling(pool):
    """compile_only compiles the embedding fit (`fit_program`) and trains nothing; a fit of
    as many runs then neither traces nor compiles it (20 runs: a bucket no other test here
    trains)."""
    events = []

    def listen(event, duration, **kwargs):
        if "compile" in event and kwargs.get("fun_name") in ("fit_embed", "jit(fit_embed)"):
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    keys = jax.random.split(jax.random.key(11), 20)
    assert regions.fit_program("latent", CFGS, 20) == regions.fit_program("latent", CFGS, 32)
    assert regions.fit_program("latent", CFGS, 20) != regions.fit_program("latent", CFGS, 2)
    assert regions.fit_program("random", CFGS, 20) is None
    # a feature method's program: one for every triplet config
    other = dataclasses.replace(CFGS, triplet=TripletConfig(epochs=3, encoder="ae"))
    assert regions.fit_program("object", CFGS, 20) == regions.fit_program("object", other, 20)
    assert regions.form_regions_batch(keys, "latent", *pool, CFGS, compile_only=True) is None
    assert events, "compile_only compiled nothing"
    events.clear()
    labels, fit = regions.form_regions_batch(keys, "latent", *pool, CFGS)
    assert not events, events
    assert labels.shape == (20, N) and np.asarray(fit.refits).shape == (20,)


def test_method_names():
    assert regions.method_key("LatentIM") == "latent" == regions.method_key("latent")
    assert [m.name for m in regions.METHODS.values()] == [
        "LatentIM", "ObjectIM", "ActionIM", "OutcomeIM", "RandomIM"]
    with pytest.raises(ValueError, match="unknown region method"):
        regions.method_key("goalIM")


# ---------------------------------------------------------------------------------------------
# bad input


def test_bad_pools_fail_clearly(pool, keys):
    codes, actions, outcomes = pool
    form = regions.form_regions_batch
    with pytest.raises(ValueError, match="object_codes must be a 2-D array"):
        form(keys, "object", codes[:, 0], actions, outcomes, CFGS)
    with pytest.raises(ValueError, match="one row per interaction"):
        form(keys, "object", codes[:-1], actions, outcomes, CFGS)
    bad = outcomes.copy()
    bad[5, 2] = np.nan
    with pytest.raises(ValueError, match="outcomes has 1 rows with NaN"):
        form(keys, "outcome", codes, actions, bad, CFGS)
    with pytest.raises(ValueError, match="fewer than the 200 needed"):
        form(keys, "object", codes[:150], actions[:150], outcomes[:150], CFGS)
    with pytest.raises(ValueError, match="keys must be"):
        form(np.arange(2), "object", codes, actions, outcomes, CFGS)
    with pytest.raises(ValueError, match="1-D array of keys"):
        form(keys[0], "object", codes, actions, outcomes, CFGS)


def test_fewer_points_than_regions_fail_clearly():
    with pytest.raises(ValueError, match="3 rows, fewer than n_regions=4"):
        clustering.fit_clusters(np.random.default_rng(0).normal(size=(3, 2)),
                                ClusterConfig(n_regions=4))
    with pytest.raises(ValueError, match="2 distinct rows, fewer than n_regions=4"):
        clustering.fit_clusters(np.repeat([[0.0, 1.0], [1.0, 0.0]], 10, axis=0),
                                ClusterConfig(n_regions=4))
    with pytest.raises(ValueError, match="NaN"):
        clustering.fit_clusters(np.full((10, 2), np.nan), ClusterConfig(n_regions=4))
    with pytest.raises(ValueError, match="smaller than n_regions"):
        RegionConfigs(region=RegionConfig(bootstrap_size=3), cluster=ClusterConfig(n_regions=4))


@pytest.mark.parametrize("kwargs", [{"method": "dbscan"}, {"n_regions": 0},
                                    {"covariance_type": "big"}, {"n_init": 0}, {"tol": 0.0},
                                    {"workers": -1}, {"parallel_min_fits": 0}])
def test_bad_cluster_config(kwargs):
    with pytest.raises(ValueError, match="ClusterConfig"):
        ClusterConfig(**kwargs)


# ---------------------------------------------------------------------------------------------
# clustering


@pytest.fixture(scope="module")
def blobs():
    rng = np.random.default_rng(1)
    centres = rng.normal(0, 4, (K, 3))
    return (centres[rng.integers(0, K, 400)] + rng.normal(0, 1, (400, 3))).astype(np.float32)


@pytest.mark.parametrize("cov", clustering.COVARIANCE_TYPES)
def test_assign_reproduces_sklearn_gmm(blobs, cov):
    from sklearn.mixture import GaussianMixture

    cfg = ClusterConfig(n_regions=K, covariance_type=cov, canonical_order=False)
    params = clustering.fit_clusters(blobs, cfg, seed=5)
    ref = GaussianMixture(K, covariance_type=cov, random_state=5).fit(blobs.astype(np.float64))
    same = np.asarray(clustering.assign(params, blobs)) == ref.predict(blobs.astype(np.float64))
    assert same.mean() > 0.995


def test_assign_reproduces_sklearn_kmeans(blobs):
    from sklearn.cluster import KMeans

    cfg = ClusterConfig(method="kmeans", n_regions=K, canonical_order=False)
    params = clustering.fit_clusters(blobs, cfg, seed=5)
    ref = KMeans(K, n_init=1, random_state=5).fit(blobs.astype(np.float64))
    same = np.asarray(clustering.assign(params, blobs)) == ref.predict(blobs.astype(np.float64))
    assert same.mean() > 0.995


def test_padded_components_keep_every_label_and_one_assign_serves_every_region_count(blobs):
    """The paper's sweep over 2-7 regions: each count's fit, padded to the bucket's 8
    components (never chosen), labels every point as unpadded, batched over runs too, and the
    compiled assign is the same program for all six counts."""
    before = clustering._assign._cache_size()
    for k in range(2, 8):
        cfg = ClusterConfig(n_regions=k, canonical_order=False)
        params = clustering.fit_clusters(blobs, cfg, seed=k)
        padded = clustering.padded_components(params)
        assert padded.means.shape == (clustering.MIN_COMPONENTS, 3)
        np.testing.assert_array_equal(np.asarray(clustering._assign(padded, blobs)),
                                      np.asarray(clustering.assign(params, blobs)))
        batched = jax.tree.map(lambda a: np.stack([a, a]), params)
        np.testing.assert_array_equal(clustering.padded_components(batched).means[1],
                                      padded.means)
    assert clustering._assign._cache_size() - before <= 1
    assert clustering.components_bucket(9) == 16
    with pytest.raises(ValueError, match="cannot pad"):
        clustering.padded_components(params, 2)


@pytest.mark.parametrize("method", clustering.CLUSTER_METHODS)
def test_fits_in_worker_processes_equal_fits_here(blobs, method):
    rng = np.random.default_rng(2)
    xs = [blobs[rng.choice(len(blobs), 300, replace=False)] for _ in range(3)]
    cfg = ClusterConfig(method=method, n_regions=K, workers=2)
    many = clustering.fit_clusters_many(xs, cfg, [4, 5, 6])
    for x, seed, got in zip(xs, [4, 5, 6], many, strict=True):
        one = clustering.fit_clusters(x, cfg, seed)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(one), strict=True):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="seeds"):
        clustering.fit_clusters_many(xs, cfg, [1, 2])


def test_fit_workers_by_batch_size(monkeypatch):
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    auto = ClusterConfig(parallel_min_fits=16)
    assert clustering.fit_workers(auto, 15) == 1  # small batches stay in this process
    assert clustering.fit_workers(auto, 40) == 16 and clustering.fit_workers(auto, 20) == 16
    assert clustering.fit_workers(ClusterConfig(workers=1), 40) == 1
    assert clustering.fit_workers(ClusterConfig(workers=4), 3) == 3


@pytest.mark.parametrize("method", clustering.CLUSTER_METHODS)
def test_canonical_order_is_by_size(blobs, method):
    params = clustering.fit_clusters(blobs, ClusterConfig(method=method, n_regions=K), seed=0)
    counts = np.bincount(np.asarray(clustering.assign(params, blobs)), minlength=K)
    assert (np.diff(counts) <= 0).all(), counts


# ---------------------------------------------------------------------------------------------
# report


def test_report_of_the_papers_regions():
    _, ann = synthetic_pool(N)
    rep = report.region_report(ann.category, ann, 5, "ideal")
    assert rep["paper_match"] and rep["missing"] == []
    assert rep["purity"]["category"] == pytest.approx(1.0)
    assert rep["purity"]["gripper"] == pytest.approx(1.0)
    assert rep["nmi"] == pytest.approx(1.0)
    assert [r["reads_as"] for r in rep["regions"]] == [
        "n_close", "n_pinch", "l_pinch", "n_power", "l_power"]
    for r in rep["regions"]:
        assert sum(r["objects"].values()) == pytest.approx(1.0)
        assert sum(r["grippers"].values()) == pytest.approx(1.0)
    table = report.format_report(rep)
    assert table.count("\n| ") == 6 and "paper's five regions: yes" in table


def test_report_of_random_regions(batch):
    _, ann = synthetic_pool(N)
    labels = batch["random"][0]
    rep = report.region_report(labels[0], ann, K, "RandomIM")
    assert not rep["paper_match"] and rep["purity"]["category"] < 0.5
    assert sum(r["n"] for r in rep["regions"]) == N
    st = report.stability(labels, ann, K, "RandomIM")
    assert st["runs"] == 2 and abs(st["ari"]["mean"]) < 0.05
    same = report.stability(np.stack([labels[0], (labels[0] + 1) % K]), ann, K)
    assert same["ari"]["min"] == pytest.approx(1.0)  # a relabelling is the same partition
    assert "over 2 runs" in report.format_stability(st)
    with pytest.raises(ValueError, match="labels must have shape"):
        report.region_report(labels[0][:-1], ann, K)
    with pytest.raises(ValueError, match="beyond n_regions"):
        report.region_report(labels[0], ann, 2)


def test_plot_latent(tmp_path):
    rng = np.random.default_rng(0)
    path = report.plot_latent(rng.normal(size=(200, 3)), rng.integers(0, 3, 200),
                              str(tmp_path / "z.png"), names=["a", "b", "c"], title="t")
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="latent must be"):
        report.plot_latent(np.zeros((10, 2)), np.zeros(10, int), str(tmp_path / "bad.png"))


def test_dataset_inputs_take_valid_rows_and_their_object_codes():
    (codes, actions, outcomes), _ = synthetic_pool(10)
    images = np.random.default_rng(0).uniform(0.6, 0.75, (9, 16, 16)).astype(np.float32)
    valid = np.ones(10, bool)
    valid[[2, 7]] = False
    data = types.SimpleNamespace(images=images, image_index=np.arange(10) % 9, valid=valid,
                                 action=actions, outcome=outcomes)
    image_codes = regions.standin_image_codes(images)
    assert image_codes.shape == (9, 8)
    rows, c, a, o = regions.dataset_inputs(data, image_codes)
    np.testing.assert_array_equal(rows, [0, 1, 3, 4, 5, 6, 8, 9])
    np.testing.assert_array_equal(c, image_codes[rows % 9])
    np.testing.assert_array_equal(a, actions[rows])
    with pytest.raises(ValueError, match="image_codes must be"):
        regions.dataset_inputs(data, image_codes[:-1])


def test_configs_are_hashable_and_frozen():
    assert hash(CFGS) == hash(RegionConfigs(region=RegionConfig(bootstrap_size=B),
                                            triplet=TripletConfig(epochs=20, batch_size=50),
                                            cluster=ClusterConfig(n_regions=K)))
    with pytest.raises(AttributeError):
        CFGS.region.bootstrap_size = 5
    assert jnp.asarray(0).dtype  # jax imported before sklearn in this module


@pytest.mark.parametrize("impl", ["route_tests_jax", "route_tests_sklearn"])
def test_routing_gives_test_rows_their_neighbours_region_and_keeps_the_rest(impl):
    from latent import routing
    from latent.routing import RoutingConfig

    route_tests = getattr(routing, impl)

    # inputs: two blobs; labels of run 0 follow the blobs except at the test rows, which carry
    # a label their inputs cannot tell (as an outcome-cut region would)
    x = np.array([[0.0, 0], [0.1, 0], [0, 0.1], [0.05, 0.05],
                  [5, 5], [5.1, 5], [5, 5.1], [5.05, 5.05]])
    labels = np.array([[0, 0, 0, 1, 1, 1, 1, 0],
                       [2, 2, 2, 2, 1, 1, 1, 1]])
    tests = np.array([[0, 0, 0, 1, 0, 0, 0, 1],
                      [0, 0, 0, 0, 0, 0, 0, 0]], bool)
    got = route_tests(labels, tests, x, RoutingConfig(neighbours=3))
    assert got[0].tolist() == [0, 0, 0, 0, 1, 1, 1, 1]  # the test rows follow their blob
    assert got[1].tolist() == labels[1].tolist()  # no test rows: unchanged
    assert labels[0].tolist() == [0, 0, 0, 1, 1, 1, 1, 0]  # the input is not modified
    with pytest.raises(ValueError, match="must both be"):
        route_tests(labels[:, :7], tests[:, :7], x)
    with pytest.raises(ValueError, match="no explorable rows"):
        route_tests(labels, np.ones_like(tests), x)
    with pytest.raises(ValueError, match="neighbours must be >= 1"):
        RoutingConfig(neighbours=0)


def test_jax_routing_equals_scikit_learns():
    """The JAX k-NN gives scikit-learn's labels: continuous inputs (no distance ties), several
    runs with their own test rows, k above a run's explorable rows, and tied votes (k = 2 of
    two labels: the lower one wins in both)."""
    from latent.routing import RoutingConfig, route_tests, route_tests_jax, route_tests_sklearn

    rng = np.random.default_rng(0)
    x = rng.normal(size=(700, 5)).astype(np.float32)
    labels = rng.integers(0, 5, (3, 700))
    tests = rng.uniform(size=(3, 700)) < 0.2
    for k in (1, 2, 15):
        cfg = RoutingConfig(neighbours=k)
        got = route_tests_jax(labels, tests, x, cfg, block=64)
        assert np.array_equal(got, route_tests_sklearn(labels, tests, x, cfg)), k
        assert np.array_equal(route_tests(labels, tests, x, RoutingConfig(k, engine="jax")), got)
        assert np.array_equal(got[~tests], labels[~tests])
    few = np.ones((1, 700), bool)
    few[0, :4] = False  # 4 explorable rows, k = 15
    assert np.array_equal(route_tests_jax(labels[:1], few, x),
                          route_tests_sklearn(labels[:1], few, x))
    # a tied vote: both neighbours of the query at 0 are 1 away, labelled 3 and 1
    xt = np.array([[0.0], [1.0], [-1.0], [10.0]], np.float32)
    lt = np.array([[0, 3, 1, 2]])
    tt = np.array([[True, False, False, False]])
    for impl in (route_tests_jax, route_tests_sklearn):
        assert impl(lt, tt, xt, RoutingConfig(neighbours=2))[0, 0] == 1
    with pytest.raises(ValueError, match="engine"):
        RoutingConfig(engine="faiss")


def _routing_reference(labels, tests, q, k):
    """The rule of `latent.routing` written out per test row: the k explorable rows nearest in
    squared distance of the quantised inputs q, a distance tie to the lower row index, then the
    most common label, a tied vote to the lowest."""
    out = labels.copy()
    for r in range(len(labels)):
        train = np.flatnonzero(~tests[r])
        for j in np.flatnonzero(tests[r]):
            d2 = np.sum(np.square(q[train].astype(np.int64) - q[j].astype(np.int64)), axis=1)
            nearest = train[np.lexsort((train, d2))[:min(k, len(train))]]
            out[r, j] = np.argmax(np.bincount(labels[r, nearest], minlength=labels.max() + 1))
    return out


def test_routing_engines_agree_where_distances_tie():
    """On grid inputs, where most distances tie, both engines give the labels of the rule
    written out (distance ties to the lower row index), for k of 1 to above the explorable
    rows; a tie of two neighbours at k = 1 goes to the lower row index; the legacy raw-input
    metric keeps the keys of configs made before `levels`."""
    from experiments.configs import config_hash
    from latent.routing import (
        RoutingConfig,
        quantised,
        route_tests,
        route_tests_jax,
        route_tests_sklearn,
    )

    rng = np.random.default_rng(1)
    grid = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = np.concatenate([grid, grid[:, :1] * 0 + 2], axis=1) * np.float32(0.37) + 0.1
    labels = rng.integers(0, 4, (3, len(x)))
    tests = rng.uniform(size=(3, len(x))) < 0.3
    q = quantised(x, 1024)
    assert q.min() == 0 and q.max() == 1023 and np.array_equal(q[:, :3] / 341, grid)
    for k in (1, 2, 6, 15, 200):
        cfg = RoutingConfig(neighbours=k)
        want = _routing_reference(labels, tests, q, k)
        assert np.array_equal(route_tests_sklearn(labels, tests, x, cfg), want), k
        assert np.array_equal(route_tests_jax(labels, tests, x, cfg, block=16), want), k
        assert np.array_equal(route_tests(labels, tests, x, cfg), want), k
    # two neighbours 1 away at k = 1: the lower row index (row 1, label 5) wins in both
    xt, lt = np.array([[0.0], [1.0], [-1.0]]), np.array([[0, 5, 3]])
    tt = np.array([[True, False, False]])
    for impl in (route_tests_jax, route_tests_sklearn):
        assert impl(lt, tt, xt, RoutingConfig(neighbours=1))[0, 0] == 5
    # the raw-input metric hashes as configs made before `levels` did
    assert config_hash(RoutingConfig(levels=0)) == "7cf40746082aedeb"
    assert config_hash(RoutingConfig(15, levels=0, engine="jax")) == "2b669a508116b3d8"
    assert config_hash(RoutingConfig()) != "7cf40746082aedeb"
    assert config_hash(RoutingConfig(engine="auto")) == config_hash(RoutingConfig())
    assert RoutingConfig().resolved_engine() == "sklearn"  # on this CPU
    with pytest.raises(ValueError, match="too many for 13 inputs: .* at most 1137"):
        quantised(np.zeros((2, 13)), 1138)
    quantised(np.zeros((2, 13)), 1137)
    with pytest.raises(ValueError, match="levels must be 0"):
        RoutingConfig(levels=1)


def test_pairwise_ari_gives_scikit_learns_adjusted_rand_index_for_every_pair():
    import itertools

    pairwise_ari = report.pairwise_ari
    rng = np.random.default_rng(3)
    similar = rng.integers(0, 5, (5, 2000))
    similar[1:] = np.where(rng.random((4, 2000)) < 0.6, similar[0], similar[1:])
    cases = [similar, rng.integers(-3, 9, (4, 301)),  # any integer labels
             np.zeros((3, 40), int),  # one cluster each: full agreement
             np.tile(np.arange(40), (3, 1)),  # every point its own cluster
             np.stack([np.arange(30) % 3, (np.arange(30) % 3) * 7 + 2, np.arange(30) % 5])]
    for labels in cases:
        assert pairwise_ari(labels) == [adjusted_rand_score(a, b) for a, b in
                                        itertools.combinations(labels, 2)]
    assert pairwise_ari(similar[:1]) == []
    with pytest.raises(ValueError, match="R, N"):
        pairwise_ari(similar[0])


def test_code_neighbours_hand_made():
    """Four cups on a circle of yaws (one code out of order) and three cylinders on a line,
    the largest cylinder's code next to a cup's."""
    angle = np.arange(4) * np.pi / 2
    cups = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    cups[[1, 2]] = cups[[2, 1]]  # yaws 1 and 2 swapped: their nearest codes are not adjacent
    cylinders = np.array([[5.0, 0.0], [6.0, 0.0], [1.2, 0.0]])  # the last beside cup 0
    codes = np.concatenate([cups, cylinders])
    types = np.array([0, 0, 0, 0, 1, 1, 1])
    values = np.array([0, 1, 2, 3, 0, 1, 2])
    nb = report.code_neighbours(codes, types, values)
    cup, cyl = nb["by_type"]["cup"], nb["by_type"]["cylinder"]
    # cup codes sit on the circle at yaws 0, 2, 1, 3: each one's nearest cup codes are at
    # +-90 degrees (ties to the lower index), i.e. yaws 0 -> 2 (no), 1 -> 0 (yes) ...
    assert cup["objects"] == 4
    assert cup["nearest_adjacent"] == pytest.approx(0.5)
    assert cup["nearest_of_own_type"] == pytest.approx(0.75)  # cup 0's nearest is a cylinder
    # cylinder 2 (code 1.2) is nearest to cylinder 0 (code 5): two grid steps
    assert cyl["nearest_adjacent"] == pytest.approx(2 / 3)
    assert cyl["nearest_of_own_type"] == pytest.approx(2 / 3)
    assert nb["min_distance"] == pytest.approx(0.2)
    # not cyclic: yaw 3 and yaw 0 are then 3 steps apart
    linear = report.code_neighbours(codes, types, values, cyclic=())
    assert linear["by_type"]["cup"]["nearest_adjacent"] <= cup["nearest_adjacent"]
