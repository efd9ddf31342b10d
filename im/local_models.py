"""One small MLP per region, stored as a stacked pytree so that all regions share one program.

Training touches one region at a time: its slice is gathered, trained, and written back with
`.at[r].set`, which leaves every other region's parameters and optimiser state bit-for-bit as
they were.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn

from im.config import ExplorationConfig
from im.minibatch import adam, epoch_order, put, take


class LocalModel(nn.Module):
    """inputs -> hidden (ReLU or linear) -> outputs: the paper's 13 -> 512 -> 5 forward model."""

    hidden: int
    outputs: int
    activation: str = "relu"

    @nn.compact
    def __call__(self, x):
        h = nn.Dense(self.hidden)(x)
        if self.activation == "relu":
            h = nn.relu(h)
        return nn.Dense(self.outputs)(h)


OPTIMIZER_FACTORIES = {"adam": adam, "sgd": optax.sgd, "rmsprop": optax.rmsprop}


def make_optimizer(cfg: ExplorationConfig) -> optax.GradientTransformation:
    return OPTIMIZER_FACTORIES[cfg.optimizer](cfg.learning_rate)


def make_local_models(cfg: ExplorationConfig, in_dim: int, out_dim: int):
    """Returns (init, predict, sq_error, train) for cfg.n_regions stacked models.

    init(key) -> (params, opt_state), each with a leading region axis.
    predict(params_r, x[..., in_dim]) -> y[..., out_dim] for one region's params.
    sq_error(params_r, x, y) -> per-row mean squared error over the outputs.
    train(params, opt_state, r, x_all, y_all, buffer_r[cap], count_r, key, epochs)
      -> (params, opt_state): `epochs` passes over buffer_r[:count_r] (rows of x_all, y_all) in
      shuffled minibatches of cfg.batch_size; the last minibatch of a pass may be partial
      (masked). Only region r changes.
    """
    module = LocalModel(cfg.hidden, out_dim, cfg.activation)
    tx = make_optimizer(cfg)
    batch = cfg.batch_size
    per_iteration = cfg.minibatches_per_iteration

    def init(key):
        # fold_in per region: region r's initial weights do not depend on how many regions
        # the program holds
        keys = jax.vmap(lambda r: jax.random.fold_in(key, r))(jnp.arange(cfg.n_regions))
        params = jax.vmap(lambda k: module.init(k, jnp.zeros((in_dim,))))(keys)
        return params, jax.vmap(tx.init)(params)

    def predict(params_r, x):
        return module.apply(params_r, x)

    def sq_error(params_r, x, y):
        return jnp.mean(jnp.square(predict(params_r, x) - y), axis=-1)

    def loss(params_r, x, y, w):
        return jnp.sum(w * sq_error(params_r, x, y)) / jnp.maximum(jnp.sum(w), 1.0)

    grad = jax.grad(loss)

    def train(params, opt_state, r, x_all, y_all, buffer_r, count_r, key, epochs):
        cap = buffer_r.shape[0]
        n_batches = (count_r + batch - 1) // batch
        if cfg.max_batches_per_epoch is not None:
            n_batches = jnp.minimum(n_batches, cfg.max_batches_per_epoch)

        def epoch(e, carry):
            p, o = carry
            order = epoch_order(key, e, count_r, cap)
            # padded once per epoch, so that the last (partial) minibatch's slice stays in range
            padded = jnp.concatenate([order, jnp.full((batch,), cap, order.dtype)])

            def minibatch(b, carry):
                p, o = carry
                slots = jax.lax.dynamic_slice_in_dim(padded, b * batch, batch)
                w = (slots < count_r).astype(x_all.dtype)
                rows = buffer_r[jnp.minimum(slots, cap - 1)]
                g = grad(p, x_all[rows], y_all[rows], w)
                updates, o = tx.update(g, o, p)
                return optax.apply_updates(p, updates), o

            def iteration(i, carry):
                # the first update of an iteration is always within the pass; later ones are
                # kept only where they are (b past the end: the carry passes through unchanged)
                carry = minibatch(i * per_iteration, carry)
                for u in range(1, per_iteration):
                    b = i * per_iteration + u
                    carry = jax.tree.map(functools.partial(jnp.where, b < n_batches),
                                         minibatch(b, carry), carry)
                return carry

            n_iterations = (n_batches + per_iteration - 1) // per_iteration
            return jax.lax.fori_loop(0, n_iterations, iteration, (p, o))

        p_r, o_r = jax.lax.fori_loop(0, epochs, epoch, (take(params, r), take(opt_state, r)))
        return put(params, r, p_r), put(opt_state, r, o_r)

    if cfg.train_kernel == "fused":
        from im import fused_training  # imports Pallas: loaded only when asked for

        train = fused_training.make_fused_train(cfg, in_dim, out_dim)
    return init, predict, sq_error, train
