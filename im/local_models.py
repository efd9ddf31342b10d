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

# the hidden units' slope below zero per ExplorationConfig.activation: as a number, not a
# branch, it can be an input, so that ReLU and linear runs share one compiled program
LEAKS = {"relu": 0.0, "linear": 1.0}


class LocalModel(nn.Module):
    """inputs -> hidden -> outputs: the paper's 13 -> 512 -> 5 forward model. Hidden units are
    h where h > 0, else leak * h: leak 0 is ReLU (the paper's), 1 linear (the Appendix's
    ablation); a ReLU's value and gradient exactly either way."""

    hidden: int
    outputs: int

    @nn.compact
    def __call__(self, x, leak=0.0):
        h = nn.Dense(self.hidden)(x)
        h = jnp.where(h > 0, h, leak * h)
        return nn.Dense(self.outputs)(h)


OPTIMIZER_FACTORIES = {"adam": adam, "sgd": optax.sgd, "rmsprop": optax.rmsprop}


def make_optimizer(cfg: ExplorationConfig) -> optax.GradientTransformation:
    return OPTIMIZER_FACTORIES[cfg.optimizer](cfg.learning_rate)


def make_local_models(cfg: ExplorationConfig, in_dim: int, out_dim: int):
    """Returns (init, predict, sq_error, train) for cfg.n_regions stacked models.

    init(key) -> (params, opt_state), each with a leading region axis.
    predict(params_r, x[..., in_dim], leak=None) -> y[..., out_dim] for one region's params.
    sq_error(params_r, x, y, leak=None) -> per-row mean squared error over the outputs.
    train(params, opt_state, r, x_all, y_all, buffer_r[cap], count_r, key, epochs, leak=None)
      -> (params, opt_state): `epochs` passes over buffer_r[:count_r] (rows of x_all, y_all) in
      shuffled minibatches of cfg.batch_size; the last minibatch of a pass may be partial
      (masked). Only region r changes.
    leak: the hidden units' slope below zero (`LocalModel`), traced or not; None: that of
    cfg.activation. The fused kernel compiles cfg.activation in and takes no other leak.
    """
    module = LocalModel(cfg.hidden, out_dim)
    cfg_leak = LEAKS[cfg.activation]
    tx = make_optimizer(cfg)
    batch = cfg.batch_size
    per_iteration = cfg.minibatches_per_iteration

    def init(key):
        # fold_in per region: region r's initial weights do not depend on how many regions
        # the program holds
        keys = jax.vmap(lambda r: jax.random.fold_in(key, r))(jnp.arange(cfg.n_regions))
        params = jax.vmap(lambda k: module.init(k, jnp.zeros((in_dim,))))(keys)
        return params, jax.vmap(tx.init)(params)

    def predict(params_r, x, leak=None):
        return module.apply(params_r, x, cfg_leak if leak is None else leak)

    def sq_error(params_r, x, y, leak=None):
        return jnp.mean(jnp.square(predict(params_r, x, leak) - y), axis=-1)

    def loss(params_r, x, y, w, leak):
        return jnp.sum(w * sq_error(params_r, x, y, leak)) / jnp.maximum(jnp.sum(w), 1.0)

    grad = jax.grad(loss)

    def train(params, opt_state, r, x_all, y_all, buffer_r, count_r, key, epochs, leak=None):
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
                g = grad(p, x_all[rows], y_all[rows], w, leak)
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
        try:  # imports Pallas' Triton backend: loaded only when asked for
            from im import fused_training
        except ImportError as e:  # JAX 0.11 deprecates the backend; a later JAX drops it
            raise ValueError(
                f"train_kernel='fused' needs Pallas' Triton backend, which JAX {jax.__version__} "
                f"does not provide ({e}); use train_kernel='xla', the default") from e

        fused = fused_training.make_fused_train(cfg, in_dim, out_dim)

        def train(params, opt_state, r, x_all, y_all, buffer_r, count_r, key, epochs,
                  leak=None):
            # cfg.activation is compiled into the kernel (pipeline.program_config keeps it
            # apart), so a leak given here is always cfg's
            return fused(params, opt_state, r, x_all, y_all, buffer_r, count_r, key, epochs)
    return init, predict, sq_error, train
