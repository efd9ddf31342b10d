"""Training the CAE and running it: the jitted trainer, codes, reconstructions and their error
(see `latent.cae`; the whole training, resumable, is `latent.cae.fit`)."""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from latent.cae.model import CAE, CAEConfig, check_images, scale_depth, unscale_depth
from mjx_sim import xla_flags


@flax.struct.dataclass
class TrainState:
    """Everything trained, as a pytree (cfg is static: part of the tree's structure)."""

    params: Any
    batch_stats: Any
    opt_state: Any
    step: jax.Array
    cfg: CAEConfig = flax.struct.field(pytree_node=False)

    def arrays(self) -> dict:
        """The arrays as a plain dict (what a checkpoint holds)."""
        return {"params": self.params, "batch_stats": self.batch_stats,
                "opt_state": self.opt_state, "step": self.step}


class CAETrainer(NamedTuple):
    """The jitted functions for one CAEConfig (`make_cae_trainer`). Images are depth in metres.

    init(key, sample_images) -> TrainState: parameters from `key` (the images give only shapes).
    train_epoch(state, key, images) -> (state, mean training BCE): one shuffled pass.
    encode(state, images) -> codes [N, code_dim] (eval mode: deterministic).
    reconstruct(state, images) -> depth (m) [N, S, S] (eval mode).
    train_step(state, images) -> (state, BCE): one step on one batch.
    losses(state, images) -> per-image mean BCE [N] (eval mode).
    recalibrate(state, images) -> state with BatchNorm statistics recomputed from `images`.
    """

    init: Any
    train_epoch: Any
    encode: Any
    reconstruct: Any
    train_step: Any
    losses: Any
    recalibrate: Any


def _pool_stats(stats: list, weights: list):
    """Pool BatchNorm {"mean", "var"} dicts of several batches (weights sum to 1). On the host:
    the same float32 operations one by one as eagerly on a device, where each layer's shape
    would compile its own program for each."""
    first = stats[0]
    if isinstance(first, dict) and set(first) == {"mean", "var"}:
        means = [np.asarray(s["mean"]) for s in stats]
        variances = [np.asarray(s["var"]) for s in stats]
        mean = sum(w * m for m, w in zip(means, weights, strict=True))
        second = sum(w * (v + m ** 2) for m, v, w in zip(means, variances, weights, strict=True))
        return {"mean": mean, "var": np.maximum(second - mean ** 2, 0.0)}
    return {k: _pool_stats([s[k] for s in stats], weights) for k in first}


def optimizer(cfg: CAEConfig) -> optax.GradientTransformation:
    """The CAE's optimiser: Adadelta, as the paper's."""
    return optax.adadelta(cfg.learning_rate, rho=cfg.rho, eps=cfg.eps)


@functools.lru_cache(maxsize=16)
def make_cae_trainer(cfg: CAEConfig) -> CAETrainer:
    """Build (and cache, per config) the CAE's jitted init, training and inference functions."""
    model = CAE(cfg)
    tx = optimizer(cfg)
    chunk = cfg.batch_size

    def prep(images):
        return scale_depth(images, cfg)[..., None]

    # one program: eagerly, each layer's initialisation compiles its own
    @xla_flags.jit_untuned
    def _init(key, x):
        variables = model.init(key, prep(x), train=False)
        params = variables["params"]
        return TrainState(params=params, batch_stats=variables["batch_stats"],
                          opt_state=tx.init(params), step=jnp.zeros((), jnp.int32), cfg=cfg)

    def init(key, sample_images):
        return _init(key, check_images(sample_images, cfg)[:1])

    def loss_fn(params, batch_stats, x):
        (logits, _), updates = model.apply({"params": params, "batch_stats": batch_stats}, x,
                                           train=True, mutable=["batch_stats"])
        loss = optax.sigmoid_binary_cross_entropy(logits, x[..., 0]).mean()
        return loss, updates["batch_stats"]

    def step(state: TrainState, x):
        (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.batch_stats, x)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return state.replace(params=params, batch_stats=batch_stats, opt_state=opt_state,
                             step=state.step + 1), loss

    @jax.jit
    def _train_step(state, images):
        return step(state, prep(images))

    @jax.jit
    def _train_batch(state, images, idx):
        return step(state, prep(images[idx]))

    def _order(key, n):
        b = min(cfg.batch_size, n)
        return jax.random.permutation(key, n)[: (n // b) * b].reshape(n // b, b)

    _epoch_order = jax.jit(_order, static_argnums=1)

    @jax.jit
    def _one_step_epoch(state, key, images):
        # an epoch of one step (the paper's: 36 images, batches of 32) as one program, its order
        # included (its mean loss is the step's): one dispatch an epoch, where the steps' loop
        # dispatches four; each waits for the GIL, which other threads of a sweep (tracing)
        # hold for most of it. Epochs of more steps keep the loop: unrolled in one program
        # they compiled longer and rounded otherwise (XLA fused across steps)
        return step(state, prep(images[_order(key, images.shape[0])[0]]))

    def _train_epoch(state, key, images):
        images = jnp.asarray(images)
        n = images.shape[0]
        if n < 2 * min(cfg.batch_size, n):
            return _one_step_epoch(state, key, images)
        # A Python loop over jitted steps, not lax.scan: on XLA:CPU convolutions inside a scan
        # (a while loop) ran ~15x slower than the same step called from Python.
        order = _epoch_order(key, n)
        losses = []
        for i in range(order.shape[0]):
            state, loss = _train_batch(state, images, order[i])
            losses.append(loss)
        return state, jnp.mean(jnp.stack(losses))

    def variables(state):
        return {"params": state.params, "batch_stats": state.batch_stats}

    # run a few times a fit: compiled without autotuning (`xla_flags.UNTUNED`)
    @xla_flags.jit_untuned
    def _encode(state, images):
        return model.apply(variables(state), prep(images), method=CAE.encode)

    @xla_flags.jit_untuned
    def _forward(state, images):
        x = prep(images)
        logits, _ = model.apply(variables(state), x, train=False)
        bce = optax.sigmoid_binary_cross_entropy(logits, x[..., 0]).mean(axis=(1, 2))
        return unscale_depth(jax.nn.sigmoid(logits), cfg), bce

    def chunked(fn, state, images):
        """fn over fixed-size chunks (padded by repeating the last image: one compile)."""
        images = check_images(images, cfg)
        n = len(images)
        pad = (-n) % chunk
        if pad:
            images = np.concatenate([images, np.repeat(images[-1:], pad, axis=0)])
        outs = [fn(state, images[i:i + chunk]) for i in range(0, len(images), chunk)]
        # joined on the host: on the device each count of chunks compiles its own program
        return jax.tree.map(lambda *xs: jax.device_put(np.concatenate(xs)[:n]), *outs)

    def train_step(state, images, validate=True):
        images = check_images(images, cfg) if validate else images
        return _train_step(state, images)

    def train_epoch(state, key, images, validate=True):
        images = check_images(images, cfg) if validate else images
        return _train_epoch(state, key, images)

    recal_model = CAE(cfg, bn_momentum=0.0)  # momentum 0: running stats := this batch's

    @xla_flags.jit_untuned
    def _chunk_stats(state, images):
        _, updates = recal_model.apply(variables(state), prep(images), train=True,
                                       mutable=["batch_stats"])
        return updates["batch_stats"]

    def recalibrate(state, images):
        """Running statistics := the training-mode statistics over all `images`.

        The images are split into ceil(N / batch_size) near-equal chunks; each chunk's per-layer
        batch mean and variance (training mode, as in a training step) are pooled exactly:
        mean = sum_k w_k m_k, var = sum_k w_k (v_k + m_k**2) - mean**2, w_k = n_k / N.
        """
        images = check_images(images, cfg)
        parts = np.array_split(images, math.ceil(len(images) / chunk))
        stats = [_chunk_stats(state, p) for p in parts]
        weights = [len(p) / len(images) for p in parts]
        return state.replace(batch_stats=_pool_stats(stats, weights))

    return CAETrainer(
        init=init,
        train_epoch=train_epoch,
        encode=lambda state, images: chunked(_encode, state, images),
        reconstruct=lambda state, images: chunked(_forward, state, images)[0],
        train_step=train_step,
        losses=lambda state, images: chunked(_forward, state, images)[1],
        recalibrate=recalibrate,
    )


def encode(state: TrainState, images) -> jax.Array:
    """Codes [N, code_dim] of depth images (m) [N, S, S] (eval mode)."""
    return make_cae_trainer(state.cfg).encode(state, images)


def encode_traced(state: TrainState, images) -> jax.Array:
    """`encode` as a pure function of jax arrays (no checks, no chunks): for programs that
    render and encode inside jit. images [N, S, S] depth (m) at the CAE's image size."""
    return CAE(state.cfg).apply({"params": state.params, "batch_stats": state.batch_stats},
                                scale_depth(images, state.cfg)[..., None], method=CAE.encode)


def downsample_traced(images, size: int | None) -> jax.Array:
    """`model.downsample` on jax arrays [..., S, S] (traceable)."""
    s = images.shape[-1]
    if size is None or s == size:
        return images
    if s % size:
        raise ValueError(f"cae_image_size {size} does not divide the images' side {s}")
    f = s // size
    return images.reshape(*images.shape[:-2], size, f, size, f).mean(axis=(-3, -1))


def reconstruct(state: TrainState, images) -> jax.Array:
    """Reconstructed depth (m) [N, S, S] (eval mode)."""
    return make_cae_trainer(state.cfg).reconstruct(state, images)


def recalibrate_batch_stats(state: TrainState, images) -> TrainState:
    """BatchNorm's running statistics recomputed from `images` (see CAETrainer.recalibrate)."""
    return make_cae_trainer(state.cfg).recalibrate(state, images)


def interaction_codes(state: TrainState, images, image_index) -> np.ndarray:
    """I_enc per interaction: each distinct image encoded once, then gathered by image_index."""
    image_index = np.asarray(image_index)
    if image_index.ndim != 1 or not np.issubdtype(image_index.dtype, np.integer):
        raise ValueError(f"image_index must be a 1-D integer array, got {image_index.dtype} "
                         f"{image_index.shape}")
    n = len(images)
    if image_index.size and (image_index.min() < 0 or image_index.max() >= n):
        raise ValueError(f"image_index must lie in [0, {n}), got [{image_index.min()}, "
                         f"{image_index.max()}]")
    return np.asarray(encode(state, images))[image_index]


def reconstruction_error(state: TrainState, images) -> dict:
    """Reconstruction error of depth images (m) [N, S, S] in eval mode.

    bce: mean binary cross-entropy against the scaled images (the training loss);
    bce_floor: its minimum, the mean binary entropy of the scaled targets;
    mse_m, rmse_m, max_abs_m: over all pixels, in metres (against the original depths, so depths
      clipped by the scaling count as error);
    object_rmse_m: RMSE over the pixels nearer than depth_max - 1 mm (the object, not the table).
    """
    cfg = state.cfg
    x = check_images(images, cfg)
    trainer = make_cae_trainer(cfg)
    recon = np.asarray(trainer.reconstruct(state, x), np.float64)
    bce = np.asarray(trainer.losses(state, x), np.float64)
    t = np.asarray(scale_depth(x, cfg), np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ent = -(np.where(t > 0, t * np.log(t), 0.0) + np.where(t < 1, (1 - t) * np.log1p(-t), 0.0))
    err = recon - x
    obj = x < cfg.depth_max - 1e-3
    return {
        "bce": float(bce.mean()),
        "bce_floor": float(ent.mean()),
        "mse_m": float(np.mean(err ** 2)),
        "rmse_m": float(np.sqrt(np.mean(err ** 2))),
        "max_abs_m": float(np.abs(err).max()),
        "object_rmse_m": float(np.sqrt(np.mean(err[obj] ** 2))) if obj.any() else 0.0,
        "n_images": len(x),
    }
