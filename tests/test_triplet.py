"""Triplet encoders (VAE, PCA, AE) and the min-max scaler on a tiny learnable toy set."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from latent import triplet
from latent.triplet import TripletConfig

N, D, LATENT = 300, 18, 3
CFG = TripletConfig(epochs=60, batch_size=50, learning_rate=3e-3)


@pytest.fixture(scope="module")
def toy():
    """18-D points on a smooth 3-D manifold (sigmoid of a linear map), plus a constant column."""
    rng = np.random.default_rng(0)
    z = rng.normal(size=(N, LATENT))
    x = 1.0 / (1.0 + np.exp(-(z @ rng.normal(size=(LATENT, D)) * 1.5)))
    x[:, 5] = 0.25  # zero range: the scaler must not divide by it
    return jnp.asarray(x * 4.0 - 1.0, jnp.float32)  # not in [0, 1]: the scaler's job


@pytest.fixture(scope="module")
def encoders():
    return {name: triplet.make_triplet_encoder(TripletConfig(**{**CFG.__dict__, "encoder": name}))
            for name in triplet.ENCODERS}


@pytest.fixture(scope="module")
def fit_runs(encoders):
    """Each encoder's fit, jitted and vmapped over runs: one compile serves every test."""
    return {name: jax.jit(jax.vmap(enc.fit)) for name, enc in encoders.items()}


def two_runs(toy):
    """Keys 0 and 1 on the toy set and its reverse."""
    return jnp.stack([jax.random.key(0), jax.random.key(1)]), jnp.stack([toy, toy[::-1]])


@pytest.fixture(scope="module")
def batched(fit_runs, toy):
    return {name: fit(*two_runs(toy)) for name, fit in fit_runs.items()}


@pytest.fixture(scope="module")
def fits(batched):
    """Run 0 of each encoder."""
    return {name: jax.tree.map(lambda a: a[0], f) for name, f in batched.items()}


def test_scaler_maps_bootstrap_to_unit_range_and_guards_constant_features(toy):
    s = triplet.fit_scaler(toy)
    xs = triplet.apply_scaler(s, toy)
    assert bool(jnp.all(jnp.isfinite(xs)))
    np.testing.assert_allclose(jnp.min(xs[:, [0, 1, 17]], axis=0), 0.0, atol=1e-6)
    np.testing.assert_allclose(jnp.max(xs[:, [0, 1, 17]], axis=0), 1.0, atol=1e-6)
    np.testing.assert_array_equal(xs[:, 5], 0.0)  # constant column: shifted, not stretched


@pytest.mark.parametrize("name", triplet.ENCODERS)
def test_output_shapes(encoders, fits, toy, name):
    enc, f = encoders[name], fits[name]
    assert enc.encode(f, toy).shape == (N, LATENT)
    assert enc.reconstruct(f, toy).shape == (N, D)
    assert f.losses.shape == ((1,) if name == "pca" else (CFG.epochs,))
    assert bool(jnp.all(jnp.isfinite(f.losses)))


@pytest.mark.parametrize("name", ["vae", "ae"])
def test_losses_fall(fits, name):
    losses = np.asarray(fits[name].losses)
    assert losses[-5:].mean() < losses[0] - 0.5, losses[[0, -1]]
    assert losses[-5:].mean() < losses[: len(losses) // 2].mean()


def test_reconstructions_beat_the_mean(encoders, fits, toy):
    xs = triplet.apply_scaler(fits["pca"].scaler, toy)
    baseline = float(jnp.mean(jnp.square(xs - xs.mean(0))))
    for name in triplet.ENCODERS:
        err = float(jnp.mean(jnp.square(encoders[name].reconstruct(fits[name], toy) - xs)))
        assert err < 0.6 * baseline, (name, err, baseline)
    assert float(jnp.sum(fits["pca"].params["explained_variance_ratio"])) > 0.9


def test_pca_matches_sklearn(encoders, fits, toy):
    from sklearn.decomposition import PCA

    xs = np.asarray(triplet.apply_scaler(fits["pca"].scaler, toy), np.float64)
    ref = PCA(LATENT).fit(xs)
    z = np.asarray(encoders["pca"].encode(fits["pca"], toy))
    np.testing.assert_allclose(np.abs(z), np.abs(ref.transform(xs)), atol=2e-4)
    np.testing.assert_allclose(fits["pca"].params["explained_variance_ratio"],
                               ref.explained_variance_ratio_, rtol=1e-4)


def test_vae_latent_is_the_posterior_mean(encoders, fits, toy):
    f = fits["vae"]
    mean, _ = triplet.VAE(CFG.hidden, LATENT, D).apply(
        f.params, triplet.apply_scaler(f.scaler, toy), method=triplet.VAE.encode)
    np.testing.assert_array_equal(encoders["vae"].encode(f, toy), mean)


def test_vmap_over_runs_matches_single_runs(encoders, fit_runs, batched, toy):
    """R VAEs train at once on R bootstraps; run 0 equals the unbatched fit (same key, data)."""
    enc = encoders["vae"]
    assert batched["vae"].losses.shape == (2, CFG.epochs)
    z = jax.vmap(enc.encode, in_axes=(0, None))(batched["vae"], toy)
    assert z.shape == (2, N, LATENT)
    single = jax.jit(enc.fit)(jax.random.key(0), toy)
    np.testing.assert_allclose(z[0], enc.encode(single, toy), atol=1e-3)
    assert not np.allclose(z[0], z[1], atol=1e-2)  # other key, other data: another encoder
    again = fit_runs["vae"](*two_runs(toy))
    np.testing.assert_array_equal(again.losses, batched["vae"].losses)  # same keys: same fit


@pytest.mark.parametrize("kwargs", [{"encoder": "tsne"}, {"epochs": 0}, {"latent_dim": 0},
                                    {"learning_rate": 0.0}, {"kl_weight": -1.0},
                                    {"ae_hidden": ()}, {"batch_size": 0}, {"init": "zeros"}])
def test_bad_config(kwargs):
    with pytest.raises(ValueError, match="TripletConfig"):
        TripletConfig(**kwargs)


def test_pca_needs_enough_features():
    enc = triplet.make_triplet_encoder(TripletConfig(encoder="pca", latent_dim=3))
    with pytest.raises(ValueError, match="needs >= 3 input features"):
        enc.fit(jax.random.key(0), jnp.ones((10, 2)))
