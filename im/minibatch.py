"""The pieces of a region's minibatch training that the XLA loop (`im.local_models`) and the
fused kernel (`im.fused_training`) share: Adam, region slices of stacked pytrees, the epoch's
shuffle."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

# Adam's defaults (optax's and Keras'), also those of im/fused_training.py
ADAM_B1, ADAM_B2, ADAM_EPS = 0.9, 0.999, 1e-8


def adam(learning_rate: float, b1: float = ADAM_B1, b2: float = ADAM_B2,
         eps: float = ADAM_EPS) -> optax.GradientTransformation:
    """optax.adam's update (same state, same defaults) with the bias corrections written as
    products with the reciprocals 1 / (1 - b**t) instead of divisions by (1 - b**t).

    Why: XLA's single-device compile rewrites `x / broadcast(c)` into `x * broadcast(1 / c)`,
    its multi-device (SPMD) compile does not, so with optax.adam one device and several devices
    differed in the last bits. Written as products, both compile to the same arithmetic and runs
    are bit-identical on any device count, given each device the same share of runs
    (tests/test_sharding.py). Equal to optax.adam to
    float32 rounding (tests/test_im.py).
    """

    def init(params):
        zeros = jax.tree.map(jnp.zeros_like, params)
        return optax.ScaleByAdamState(count=jnp.zeros([], jnp.int32), mu=zeros,
                                      nu=jax.tree.map(jnp.zeros_like, params))

    def update(grads, state, params=None):
        del params
        mu = jax.tree.map(lambda g, m: (1 - b1) * g + b1 * m, grads, state.mu)
        nu = jax.tree.map(lambda g, v: (1 - b2) * (g * g) + b2 * v, grads, state.nu)
        count = optax.safe_increment(state.count)
        inv_c1, inv_c2 = 1 / (1 - b1 ** count), 1 / (1 - b2 ** count)
        updates = jax.tree.map(
            lambda m, v: (m * inv_c1.astype(m.dtype))
            / (jnp.sqrt(v * inv_c2.astype(v.dtype)) + eps) * -learning_rate, mu, nu)
        return updates, optax.ScaleByAdamState(count=count, mu=mu, nu=nu)

    return optax.GradientTransformation(init, update)



def take(tree, r):
    """Region r's slice of a stacked pytree."""
    return jax.tree.map(lambda a: a[r], tree)


def put(tree, r, part):
    """The stacked pytree with region r's slice replaced (others untouched)."""
    return jax.tree.map(lambda a, p: a.at[r].set(p), tree, part)


def epoch_order(key, e, count, cap):
    """Epoch e's visiting order of a region's buffer slots: the filled ones (slots < count) in
    random order, then the empty ones, which the minibatch loop never reaches."""
    pos = jnp.arange(cap)
    return jnp.argsort(jnp.where(pos < count, jax.random.uniform(jax.random.fold_in(key, e),
                                                                  (cap,)), 2.0))
