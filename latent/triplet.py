"""Triplet encoders: an interaction's (I_enc, action, outcome) vector -> a 3-D latent point.

Paper Section III-C: the 18-D concatenation (I_enc 8 + action 5 + outcome 5), scaled to [0, 1] by a
min-max scaler fitted on the bootstrap set, goes through a VAE (18 -> 9 ReLU -> 3-D Gaussian with
mean and log-variance; a mirrored decoder with a sigmoid output; binary cross-entropy plus KL; Adam,
batch 100). The latent of a point is the posterior mean. The Appendix's alternatives are PCA with
three components and a deterministic autoencoder (18 -> 32, 16, 8, 4 tanh -> 3, mirrored decoder).

`make_triplet_encoder(cfg)` returns two pure functions, `fit(key, x[n, D]) -> TripletFit` and
`encode(fit, x[N, D]) -> z[N, latent_dim]`. Both are jittable and `jax.vmap`-able over runs: a whole
training run (epochs x shuffled minibatches) is one `lax.scan`, so R encoders train at once on R
bootstraps [R, n, D] with `jax.jit(jax.vmap(fit))(keys, xs)`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

ENCODERS = ("vae", "pca", "ae")
INITS = ("lecun_normal", "glorot_uniform")


@dataclasses.dataclass(frozen=True)
class TripletConfig:
    """The latent-space encoder (paper Section III-C and Appendix).

    encoder: "vae" (paper), "pca" (Appendix, linear) or "ae" (Appendix, deterministic autoencoder).
    latent_dim: latent dimensions (paper: 3).
    hidden: the VAE's intermediate layer, encoder and decoder (paper: 9, ReLU).
    ae_hidden: the autoencoder's encoder layers, tanh (paper: 32, 16, 8, 4); the decoder mirrors
      them. Its bottleneck is linear.
    epochs: passes over the bootstrap set (not given in the paper). On the simulated data's
      700-interaction bootstraps (7 minibatches a pass) the VAE's loss levels off by ~1000
      passes (mean final loss over 40 runs: 11.75 at 300, 11.50 at 1000); over 20 runs the
      LatentIM regions read as the paper's five in 11 at 300 and 14 at 1000 passes. Longer
      training prunes latent dimensions (KL): at 1000 passes most runs keep one or two
      dimensions with std ~1 and the rest near 0.01.
    batch_size: minibatch size (paper: 100). Each epoch is n // batch_size shuffled minibatches
      (the remainder is dropped: none for n = 700); with n < batch_size, one batch of all n.
    learning_rate: Adam step size (Keras' default 1e-3; the paper names Adam only).
    kl_weight: weight of the KL term (1 is the VAE loss of Kingma and Welling).
    init: kernel initialisation, "lecun_normal" (flax's default) or "glorot_uniform" (Keras'
      default, what the paper's Keras model had); biases start at zero.
    min_range: scaler guard: features whose bootstrap range is below this are shifted to 0 but not
      stretched (a constant feature would otherwise divide by zero).
    """

    encoder: str = "vae"
    latent_dim: int = 3
    hidden: int = 9
    ae_hidden: tuple[int, ...] = (32, 16, 8, 4)
    epochs: int = 1000
    batch_size: int = 100
    learning_rate: float = 1e-3
    kl_weight: float = 1.0
    init: str = "lecun_normal"
    min_range: float = 1e-8

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise ValueError(f"TripletConfig.encoder must be one of {ENCODERS}, "
                             f"got {self.encoder!r}")
        for name in ("latent_dim", "hidden", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"TripletConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.ae_hidden or any(h < 1 for h in self.ae_hidden):
            raise ValueError(f"TripletConfig.ae_hidden must be non-empty, each >= 1, "
                             f"got {self.ae_hidden}")
        if self.init not in INITS:
            raise ValueError(f"TripletConfig.init must be one of {INITS}, got {self.init!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"TripletConfig.learning_rate must be > 0, got {self.learning_rate}")
        if not self.kl_weight >= 0:
            raise ValueError(f"TripletConfig.kl_weight must be >= 0, got {self.kl_weight}")
        if not self.min_range > 0:
            raise ValueError(f"TripletConfig.min_range must be > 0, got {self.min_range}")


# ---------------------------------------------------------------------------------------------
# min-max scaler


@struct.dataclass
class Scaler:
    """x_scaled = (x - low) * inv_range; bootstrap points land in [0, 1]."""

    low: jax.Array  # [D]
    inv_range: jax.Array  # [D]; 1 where the range is (near) zero


def fit_scaler(x, min_range: float = 1e-8) -> Scaler:
    """Per-feature min-max scaler fitted on x [n, D] (jittable, vmappable)."""
    low, high = jnp.min(x, axis=0), jnp.max(x, axis=0)
    span = high - low
    return Scaler(low=low, inv_range=1.0 / jnp.where(span > min_range, span, 1.0))


def apply_scaler(scaler: Scaler, x):
    """Scale x [..., D]. Points outside the bootstrap's range map outside [0, 1] (no clipping,
    as scikit-learn's MinMaxScaler)."""
    return (x - scaler.low) * scaler.inv_range


# ---------------------------------------------------------------------------------------------
# models


class VAE(nn.Module):
    """D -> hidden (ReLU) -> (mean, log-variance) [latent]; z -> hidden (ReLU) -> D logits."""

    hidden: int
    latent_dim: int
    out_dim: int

    def setup(self):
        self.enc_hidden = nn.Dense(self.hidden)
        self.enc_mean = nn.Dense(self.latent_dim)
        self.enc_logvar = nn.Dense(self.latent_dim)
        self.dec_hidden = nn.Dense(self.hidden)
        self.dec_out = nn.Dense(self.out_dim)

    def encode(self, x):
        h = nn.relu(self.enc_hidden(x))
        return self.enc_mean(h), self.enc_logvar(h)

    def decode(self, z):
        return self.dec_out(nn.relu(self.dec_hidden(z)))  # logits; sigmoid gives the output

    def __call__(self, x, eps):
        mean, logvar = self.encode(x)
        z = mean + jnp.exp(0.5 * logvar) * eps
        return self.decode(z), mean, logvar


class AE(nn.Module):
    """D -> hidden... (tanh) -> latent (linear) -> reversed hidden... (tanh) -> D logits."""

    hidden: tuple[int, ...]
    latent_dim: int
    out_dim: int

    def setup(self):
        self.enc = [nn.Dense(h) for h in self.hidden]
        self.bottleneck = nn.Dense(self.latent_dim)
        self.dec = [nn.Dense(h) for h in reversed(self.hidden)]
        self.out = nn.Dense(self.out_dim)

    def encode(self, x):
        for layer in self.enc:
            x = jnp.tanh(layer(x))
        return self.bottleneck(x)

    def decode(self, z):
        for layer in self.dec:
            z = jnp.tanh(layer(z))
        return self.out(z)

    def __call__(self, x):
        return self.decode(self.encode(x))


def bce(logits, targets):
    """Binary cross-entropy of sigmoid(logits) against targets in [0, 1], summed over features."""
    return jnp.sum(optax.sigmoid_binary_cross_entropy(logits, targets), axis=-1)


def kl_to_standard_normal(mean, logvar):
    """KL(N(mean, exp(logvar)) || N(0, I)), summed over latent dimensions."""
    return -0.5 * jnp.sum(1.0 + logvar - jnp.square(mean) - jnp.exp(logvar), axis=-1)


# ---------------------------------------------------------------------------------------------
# encoders


@struct.dataclass
class TripletFit:
    """A fitted encoder: the scaler, the model parameters and the training curve.

    losses: per-epoch mean minibatch loss for "vae" / "ae" (per interaction: summed BCE, plus KL
      for the VAE); for "pca", one value, the mean squared reconstruction error of the scaled
      bootstrap.
    """

    scaler: Scaler
    params: Any
    losses: jax.Array


class TripletEncoder(NamedTuple):
    """fit(key, x[n, D]) -> TripletFit; encode(fit, x[N, D]) -> z[N, latent_dim] (posterior
    mean for the VAE). reconstruct(fit, x) -> x_hat in scaled units (for checks)."""

    fit: Callable
    encode: Callable
    reconstruct: Callable


def init_params(module: nn.Module, key, *example_inputs, init: str = "lecun_normal"):
    """Kernels from one random draw, zero biases.

    init: "lecun_normal" (flax's default: truncated normal, variance 1 / fan_in) or
    "glorot_uniform" (Keras' default: U(-l, l), l = sqrt(6 / (fan_in + fan_out))).
    One draw for all kernels, because flax's per-layer initialisers each compile their own
    random-number program, which costs seconds of XLA compile time per encoder on CPU.
    """
    shapes = jax.eval_shape(lambda: module.init(jax.random.key(0), *example_inputs))
    paths, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    is_kernel = [getattr(p[-1], "key", None) == "kernel" for p, _ in paths]
    sizes = [leaf.size if k else 0 for (_, leaf), k in zip(paths, is_kernel, strict=True)]
    total = (max(sum(sizes), 1),)
    if init == "glorot_uniform":
        draw = jax.random.uniform(key, total, minval=-1.0, maxval=1.0)
    elif init == "lecun_normal":  # flax's variance_scaling(1, "fan_in", "truncated_normal")
        draw = jax.random.truncated_normal(key, -2.0, 2.0, total) / 0.87962566103423978
    else:
        raise ValueError(f"init must be one of {INITS}, got {init!r}")
    leaves, offset = [], 0
    for (_, leaf), kernel, size in zip(paths, is_kernel, sizes, strict=True):
        if kernel:
            fan_in, fan_out = leaf.shape[-2], leaf.shape[-1]
            scale = ((6.0 / (fan_in + fan_out)) ** 0.5 if init == "glorot_uniform"
                     else (1.0 / fan_in) ** 0.5)
            leaves.append((draw[offset:offset + size] * scale).reshape(leaf.shape)
                          .astype(leaf.dtype))
            offset += size
        else:
            leaves.append(jnp.zeros(leaf.shape, leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _train(cfg: TripletConfig, params0, loss_fn, xs, key, noise_dim: int = 0):
    """Adam over cfg.epochs shuffled passes of minibatches, all in one scan.

    loss_fn(params, batch, noise) -> scalar, noise [batch, noise_dim] standard normal (the VAE's
    reparameterisation). Returns (params, per-epoch mean loss [epochs]). One normal draw per
    epoch gives both the shuffle (argsort of iid normals) and the noise: every extra random
    call in the loop would add its own compile time.
    """
    n = xs.shape[0]
    bs = min(cfg.batch_size, n)
    n_batches = n // bs
    tx = optax.adam(cfg.learning_rate)
    grad_fn = jax.value_and_grad(loss_fn)

    def step(carry, inp):
        params, opt_state = carry
        rows, noise = inp
        loss, grads = grad_fn(params, xs[rows], noise)
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    def epoch(carry, e):
        draw = jax.random.normal(jax.random.fold_in(key, e), (n + n_batches * bs * noise_dim,),
                                 xs.dtype)
        rows = jnp.argsort(draw[:n])[:n_batches * bs].reshape(n_batches, bs)
        noise = draw[n:].reshape(n_batches, bs, noise_dim)
        carry, losses = jax.lax.scan(step, carry, (rows, noise))
        return carry, jnp.mean(losses)

    (params, _), losses = jax.lax.scan(epoch, (params0, tx.init(params0)),
                                       jnp.arange(cfg.epochs))
    return params, losses


def _make_vae(cfg: TripletConfig) -> TripletEncoder:
    def model(dim):
        return VAE(cfg.hidden, cfg.latent_dim, dim)

    def fit(key, x):
        scaler = fit_scaler(x, cfg.min_range)
        xs = apply_scaler(scaler, x)
        vae = model(x.shape[-1])
        k_init, k_train = jax.random.split(key)
        params = init_params(vae, k_init, xs[:1], jnp.zeros((1, cfg.latent_dim), xs.dtype),
                             init=cfg.init)

        def loss_fn(p, batch, eps):
            logits, mean, logvar = vae.apply(p, batch, eps)
            return jnp.mean(bce(logits, batch) + cfg.kl_weight * kl_to_standard_normal(
                mean, logvar))

        params, losses = _train(cfg, params, loss_fn, xs, k_train, noise_dim=cfg.latent_dim)
        return TripletFit(scaler=scaler, params=params, losses=losses)

    def encode(f, x):
        mean, _ = model(x.shape[-1]).apply(f.params, apply_scaler(f.scaler, x),
                                           method=VAE.encode)
        return mean

    def reconstruct(f, x):
        vae = model(x.shape[-1])
        z = encode(f, x)
        return jax.nn.sigmoid(vae.apply(f.params, z, method=VAE.decode))

    return TripletEncoder(fit, encode, reconstruct)


def _make_ae(cfg: TripletConfig) -> TripletEncoder:
    def model(dim):
        return AE(tuple(cfg.ae_hidden), cfg.latent_dim, dim)

    def fit(key, x):
        scaler = fit_scaler(x, cfg.min_range)
        xs = apply_scaler(scaler, x)
        ae = model(x.shape[-1])
        k_init, k_train = jax.random.split(key)
        params = init_params(ae, k_init, xs[:1], init=cfg.init)

        def loss_fn(p, batch, _noise):
            return jnp.mean(bce(ae.apply(p, batch), batch))

        params, losses = _train(cfg, params, loss_fn, xs, k_train)
        return TripletFit(scaler=scaler, params=params, losses=losses)

    def encode(f, x):
        return model(x.shape[-1]).apply(f.params, apply_scaler(f.scaler, x), method=AE.encode)

    def reconstruct(f, x):
        return jax.nn.sigmoid(model(x.shape[-1]).apply(f.params, apply_scaler(f.scaler, x)))

    return TripletEncoder(fit, encode, reconstruct)


def _make_pca(cfg: TripletConfig) -> TripletEncoder:
    k = cfg.latent_dim

    def fit(key, x):
        del key  # deterministic
        if x.shape[-1] < k:
            raise ValueError(f"PCA with latent_dim={k} needs >= {k} input features, "
                             f"got {x.shape[-1]}")
        scaler = fit_scaler(x, cfg.min_range)
        xs = apply_scaler(scaler, x)
        mean = jnp.mean(xs, axis=0)
        _, s, vt = jnp.linalg.svd(xs - mean, full_matrices=False)
        comps = vt[:k].T  # [D, k]
        # sign convention (as scikit-learn's svd_flip on V): largest |loading| positive
        pivot = jnp.take_along_axis(comps, jnp.argmax(jnp.abs(comps), axis=0)[None], axis=0)
        comps = comps * jnp.where(pivot < 0, -1.0, 1.0)
        var = jnp.square(s)
        params = {"mean": mean, "components": comps,
                  "explained_variance_ratio": var[:k] / jnp.maximum(jnp.sum(var), 1e-30)}
        recon = (xs - mean) @ comps @ comps.T + mean
        return TripletFit(scaler=scaler, params=params,
                          losses=jnp.mean(jnp.square(recon - xs))[None])

    def encode(f, x):
        return (apply_scaler(f.scaler, x) - f.params["mean"]) @ f.params["components"]

    def reconstruct(f, x):
        return encode(f, x) @ f.params["components"].T + f.params["mean"]

    return TripletEncoder(fit, encode, reconstruct)


_BUILDERS = {"vae": _make_vae, "pca": _make_pca, "ae": _make_ae}


def make_triplet_encoder(cfg: TripletConfig = TripletConfig()) -> TripletEncoder:
    """The encoder named by cfg.encoder, as pure (fit, encode, reconstruct) functions."""
    return _BUILDERS[cfg.encoder](cfg)
