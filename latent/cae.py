"""Object encoder: a convolutional autoencoder (CAE) on the top-down depth images.

The paper (Sec. III-B, IV "System Hyper-Parameters") encodes each object's 128x128 depth image
into an 8-D code, I_enc, with a CAE of convolutions with 512, 256, 128, 64, 32, 16 and 8 channels,
each followed by batch normalisation and max pooling, trained with binary cross-entropy and
Adadelta. Everything else here is a choice, documented where it is made:

* Input scaling: depth d (metres, z-depth) -> x = clip((depth_max - d) / (depth_max - depth_min),
  0, 1). The defaults (0.60, 0.75) are the scene's range: the table reads 0.75 m and the tallest
  object tops (15 cm cups and cylinders, 7.5 cm-radius spheres) read 0.60 m, so the table is 0 and
  the objects are bright. BCE is taken against these [0, 1] targets; its minimum is then the mean
  binary entropy of the targets, not 0 (`reconstruction_error` reports it as `bce_floor`).
* Encoder layer: Conv(c, kernel x kernel, SAME, no bias) -> BatchNorm -> ReLU -> MaxPool(2, 2).
  The paper names no activation; ReLU after BN is the usual Keras CAE.
* Bottleneck ("conv" or "dense", `CAEConfig.bottleneck`): image_size must be divisible by
  2**len(channels) (ValueError otherwise), so the pooled map is s x s with
  s = image_size / 2**len(channels). When s == 1 and channels[-1] == code_dim, as with the paper's
  seven pools taking 128 to 1x1 with 8 channels, the code *is* the last layer's output ("conv"):
  that layer has no ReLU (Conv -> BN -> MaxPool), so the code is not clipped at 0 and no code unit
  can die. Otherwise ("dense", e.g. channels=(8, 4) at 16x16) the last layer keeps its ReLU and a
  linear Dense maps the flattened s x s x channels[-1] map to code_dim.
* Decoder, the mirror image: ("dense": Dense(s*s*channels[-1]) -> ReLU -> reshape; "conv": the
  code as a 1x1 x code_dim map), then for c in reversed(channels): Conv(c) -> BatchNorm -> ReLU ->
  nearest-neighbour 2x upsampling; then Conv(1) with bias giving logits; sigmoid(logits) is the
  reconstruction in [0, 1], mapped back to metres for `reconstruct`.
* BatchNorm: Keras' defaults (momentum 0.99, epsilon 1e-3). Training uses batch statistics,
  `encode`/`reconstruct`/`reconstruction_error` use the running ones (deterministic). With only
  36 distinct images (one or two steps an epoch) the running averages lag the weights, so
  `fit_cae` ends by recomputing them from the training images (`recalibrate_batch_stats`, on by
  `CAEConfig.recalibrate_bn`). On the paper dataset's 36 images (channels (32, 32, 16, 16, 8, 8,
  8), batch 18) this cut the eval-mode BCE from 0.113 to 0.018 after 100 epochs; by 700 epochs the
  running averages had caught up and it changed little.
* Optimiser: optax.adadelta with learning_rate 1.0, rho 0.95, eps 1e-6 (Zeiler 2012; old Keras:
  1.0, 0.95, 1e-7). Minibatches: a fresh permutation every epoch, the remainder (N mod batch)
  dropped so every step has the same shape and BatchNorm never sees a tiny batch; with
  N < batch_size the batch is all N.

The training images are the *distinct* objects' depth images (the dataset stores each once);
every interaction gets its object's code through `interaction_codes` (images[image_index]).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Any, NamedTuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from latent import checkpoint

CHECKPOINT_KIND = "latent.cae"
CHECKPOINT_FORMAT = 1


@dataclasses.dataclass(frozen=True)
class CAEConfig:
    """The CAE's architecture, input scaling and training.

    channels: output channels of the encoder's convolutions, in order; each is followed by
      BatchNorm and a 2x2 max pooling. The paper's stack is (512, 256, 128, 64, 32, 16, 8).
    image_size: side of the square input images (px); must be divisible by 2**len(channels).
    code_dim: size of the bottleneck, I_enc (8 in the paper).
    kernel: convolution kernel side (odd). The paper does not give it; 3 is the usual.
    epochs: passes over the training images in `fit_cae`. An epoch of the 36 distinct images at
      batch 32 is a single step, so this is large.
    batch_size: images per training step (and per chunk when encoding).
    learning_rate, rho, eps: Adadelta's (optax.adadelta); 1.0 is Adadelta's usual rate.
    bn_momentum, bn_epsilon: BatchNorm's running-average momentum and variance epsilon.
    depth_min, depth_max: depth (m) mapped to 1 and to 0; depths outside are clipped.
    recalibrate_bn: whether `fit_cae` recomputes BatchNorm's running statistics at the end.
    seed: PRNG seed for initialisation and shuffling in `fit_cae`.
    """

    channels: tuple[int, ...] = (512, 256, 128, 64, 32, 16, 8)
    image_size: int = 128
    code_dim: int = 8
    kernel: int = 3
    epochs: int = 1000
    batch_size: int = 32
    learning_rate: float = 1.0
    rho: float = 0.95
    eps: float = 1e-6
    bn_momentum: float = 0.99
    bn_epsilon: float = 1e-3
    depth_min: float = 0.60
    depth_max: float = 0.75
    recalibrate_bn: bool = True
    seed: int = 0

    def __post_init__(self):
        try:
            channels = tuple(int(c) for c in self.channels)
        except TypeError as e:
            raise ValueError(f"CAEConfig.channels must be a sequence of ints, got "
                             f"{self.channels!r}") from e
        object.__setattr__(self, "channels", channels)
        if not channels or min(channels) < 1:
            raise ValueError(f"CAEConfig.channels must be non-empty positive ints, got {channels}")
        for name in ("image_size", "code_dim", "kernel", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CAEConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.epochs < 0:
            raise ValueError(f"CAEConfig.epochs must be >= 0, got {self.epochs}")
        if self.kernel % 2 != 1:
            raise ValueError(f"CAEConfig.kernel must be odd (SAME padding), got {self.kernel}")
        factor = 2 ** len(channels)
        if self.image_size % factor:
            raise ValueError(
                f"CAEConfig.image_size ({self.image_size}) must be divisible by "
                f"2**len(channels) = {factor}: {len(channels)} max poolings halve it each time "
                f"and the decoder must mirror them back to the same size")
        if not (self.learning_rate > 0 and 0 < self.rho < 1 and self.eps > 0):
            raise ValueError("CAEConfig needs learning_rate > 0, 0 < rho < 1 and eps > 0")
        if not (0 <= self.bn_momentum < 1 and self.bn_epsilon > 0):
            raise ValueError("CAEConfig needs 0 <= bn_momentum < 1 and bn_epsilon > 0")
        if not (math.isfinite(self.depth_min) and math.isfinite(self.depth_max)
                and self.depth_max > self.depth_min):
            raise ValueError(f"CAEConfig needs finite depth_min < depth_max, got "
                             f"({self.depth_min}, {self.depth_max})")

    @property
    def bottleneck_size(self) -> int:
        """Side of the encoder's last pooled map."""
        return self.image_size // 2 ** len(self.channels)

    @property
    def bottleneck(self) -> str:
        """"conv": the last layer's 1x1 x code_dim output is the code; "dense": a Dense makes it."""
        if self.bottleneck_size == 1 and self.channels[-1] == self.code_dim:
            return "conv"
        return "dense"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CAEConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown CAEConfig fields {sorted(unknown)}")
        return cls(**d)


# ----------------------------------------------------------------------------------------------
# Model


def _upsample(x):
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


class Encoder(nn.Module):
    """[N, S, S, 1] in [0, 1] -> codes [N, code_dim]."""

    cfg: CAEConfig
    bn_momentum: float | None = None  # None: cfg.bn_momentum (0.0 to recalibrate)

    @nn.compact
    def __call__(self, x, train: bool):
        cfg = self.cfg
        momentum = cfg.bn_momentum if self.bn_momentum is None else self.bn_momentum
        conv_code = cfg.bottleneck == "conv"
        for i, c in enumerate(cfg.channels):
            x = nn.Conv(c, (cfg.kernel, cfg.kernel), padding="SAME", use_bias=False,
                        name=f"conv{i}")(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=momentum,
                             epsilon=cfg.bn_epsilon, name=f"bn{i}")(x)
            if not (conv_code and i == len(cfg.channels) - 1):
                x = nn.relu(x)
            x = nn.max_pool(x, (2, 2), strides=(2, 2))
        x = x.reshape(x.shape[0], -1)
        if not conv_code:
            x = nn.Dense(cfg.code_dim, name="code")(x)
        return x


class Decoder(nn.Module):
    """codes [N, code_dim] -> logits [N, S, S]."""

    cfg: CAEConfig
    bn_momentum: float | None = None

    @nn.compact
    def __call__(self, z, train: bool):
        cfg = self.cfg
        momentum = cfg.bn_momentum if self.bn_momentum is None else self.bn_momentum
        s, n = cfg.bottleneck_size, z.shape[0]
        if cfg.bottleneck == "conv":
            x = z.reshape(n, 1, 1, cfg.code_dim)
        else:
            x = nn.relu(nn.Dense(s * s * cfg.channels[-1], name="uncode")(z))
            x = x.reshape(n, s, s, cfg.channels[-1])
        last = len(cfg.channels) - 1
        for j, c in enumerate(reversed(cfg.channels)):
            x = nn.Conv(c, (cfg.kernel, cfg.kernel), padding="SAME", use_bias=False,
                        name=f"conv{last - j}")(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=momentum,
                             epsilon=cfg.bn_epsilon, name=f"bn{last - j}")(x)
            x = _upsample(nn.relu(x))
        x = nn.Conv(1, (cfg.kernel, cfg.kernel), padding="SAME", name="out")(x)
        return x[..., 0]


class CAE(nn.Module):
    """The autoencoder: __call__ gives (logits [N, S, S], codes [N, code_dim])."""

    cfg: CAEConfig
    bn_momentum: float | None = None

    def setup(self):
        self.encoder = Encoder(self.cfg, self.bn_momentum)
        self.decoder = Decoder(self.cfg, self.bn_momentum)

    def __call__(self, x, train: bool):
        z = self.encoder(x, train)
        return self.decoder(z, train), z

    def encode(self, x):
        return self.encoder(x, False)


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


# ----------------------------------------------------------------------------------------------
# Inputs


def check_images(images, cfg: CAEConfig) -> np.ndarray:
    """Validate depth images (metres) [N, S, S]; returns them as float32 numpy."""
    try:
        arr = np.asarray(images)
    except Exception as e:  # noqa: BLE001  (whatever it was, it is not an image array)
        raise ValueError(f"depth images must be an array, got {type(images).__name__}") from e
    s = cfg.image_size
    if arr.ndim != 3 or arr.shape[1:] != (s, s):
        raise ValueError(f"depth images must have shape [N, {s}, {s}] (metres), got "
                         f"{arr.shape}")
    if arr.shape[0] < 1:
        raise ValueError("depth images: need at least one image, got N = 0")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"depth images must be real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float32)
    bad = ~np.isfinite(arr)
    if bad.any():
        first = int(np.argmax(bad.reshape(len(arr), -1).any(axis=1)))
        raise ValueError(f"depth images contain {int(bad.sum())} non-finite values (NaN/inf), "
                         f"first in image {first}")
    return arr


def scale_depth(depth, cfg: CAEConfig):
    """Depth (m) -> [0, 1], near bright: clip((depth_max - d) / (depth_max - depth_min), 0, 1)."""
    return jnp.clip((cfg.depth_max - depth) / (cfg.depth_max - cfg.depth_min), 0.0, 1.0)


def unscale_depth(x, cfg: CAEConfig):
    """[0, 1] -> depth (m), the inverse of `scale_depth` on [depth_min, depth_max]."""
    return cfg.depth_max - x * (cfg.depth_max - cfg.depth_min)


# ----------------------------------------------------------------------------------------------
# Training and inference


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
    """Pool BatchNorm {"mean", "var"} dicts of several batches (weights sum to 1)."""
    first = stats[0]
    if isinstance(first, dict) and set(first) == {"mean", "var"}:
        mean = sum(w * s["mean"] for s, w in zip(stats, weights, strict=True))
        second = sum(w * (s["var"] + s["mean"] ** 2) for s, w in zip(stats, weights, strict=True))
        return {"mean": mean, "var": jnp.maximum(second - mean ** 2, 0.0)}
    return {k: _pool_stats([s[k] for s in stats], weights) for k in first}


@functools.lru_cache(maxsize=16)
def make_cae_trainer(cfg: CAEConfig) -> CAETrainer:
    """Build (and cache, per config) the CAE's jitted init, training and inference functions."""
    model = CAE(cfg)
    tx = optax.adadelta(cfg.learning_rate, rho=cfg.rho, eps=cfg.eps)
    chunk = cfg.batch_size

    def prep(images):
        return scale_depth(images, cfg)[..., None]

    def init(key, sample_images):
        x = prep(jnp.asarray(check_images(sample_images, cfg)[:1]))
        variables = model.init(key, x, train=False)
        params = variables["params"]
        return TrainState(params=params, batch_stats=variables["batch_stats"],
                          opt_state=tx.init(params), step=jnp.zeros((), jnp.int32), cfg=cfg)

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

    @functools.partial(jax.jit, static_argnums=1)
    def _epoch_order(key, n):
        b = min(cfg.batch_size, n)
        return jax.random.permutation(key, n)[: (n // b) * b].reshape(n // b, b)

    def _train_epoch(state, key, images):
        # A Python loop over jitted steps, not lax.scan: on XLA:CPU convolutions inside a scan
        # (a while loop) ran ~15x slower than the same step called from Python.
        images = jnp.asarray(images)
        order = _epoch_order(key, images.shape[0])
        losses = []
        for i in range(order.shape[0]):
            state, loss = _train_batch(state, images, order[i])
            losses.append(loss)
        return state, jnp.mean(jnp.stack(losses))

    def variables(state):
        return {"params": state.params, "batch_stats": state.batch_stats}

    @jax.jit
    def _encode(state, images):
        return model.apply(variables(state), prep(images), method=CAE.encode)

    @jax.jit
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
        return jax.tree.map(lambda *xs: jnp.concatenate(xs)[:n], *outs)

    def train_step(state, images, validate=True):
        images = check_images(images, cfg) if validate else images
        return _train_step(state, images)

    def train_epoch(state, key, images, validate=True):
        images = check_images(images, cfg) if validate else images
        return _train_epoch(state, key, images)

    recal_model = CAE(cfg, bn_momentum=0.0)  # momentum 0: running stats := this batch's

    @jax.jit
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


def fit_cae(images, cfg: CAEConfig = CAEConfig(), progress: bool = True,
            key: jax.Array | None = None) -> tuple[TrainState, dict]:
    """Train a CAE on depth images (m) [N, S, S] for cfg.epochs epochs.

    key: PRNG key for initialisation and shuffling (default: PRNGKey(cfg.seed)).
    Returns (state, history) with history["loss"]: mean training-mode BCE per epoch,
    history["epoch_s"]: wall time per epoch, history["final"]: `reconstruction_error` at the end
    (eval mode, after BatchNorm recalibration if cfg.recalibrate_bn).
    """
    x = check_images(images, cfg)
    trainer = make_cae_trainer(cfg)
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    init_key, train_key = jax.random.split(key)
    state = trainer.init(init_key, x[:1])
    xd = jnp.asarray(x)
    losses, times = [], []
    epochs = range(cfg.epochs)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        epochs = bar = tqdm(epochs, desc="CAE", unit="epoch")
    for epoch in epochs:
        t0 = time.perf_counter()
        state, loss = trainer.train_epoch(state, jax.random.fold_in(train_key, epoch), xd,
                                          validate=False)
        losses.append(float(loss))
        times.append(time.perf_counter() - t0)
        if bar is not None:
            bar.set_postfix(bce=f"{losses[-1]:.5f}")
    if bar is not None:
        bar.close()
    if cfg.recalibrate_bn and cfg.epochs > 0:
        state = trainer.recalibrate(state, x)
    history = {"loss": np.asarray(losses, np.float64), "epoch_s": np.asarray(times),
               "final": reconstruction_error(state, x)}
    return state, history


# ----------------------------------------------------------------------------------------------
# Evaluation and pictures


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


def reconstruction_png(state: TrainState, images, path: str, columns: int = 6,
                       titles: list[str] | None = None, max_images: int = 64) -> str:
    """Save originals beside their reconstructions: pairs (original | reconstruction), `columns`
    pairs a row, both in the scaled [0, 1] depth (bright = near), on one grey scale."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cfg = state.cfg
    x = check_images(images, cfg)[:max_images]
    recon = np.asarray(reconstruct(state, x))
    orig01 = np.asarray(scale_depth(x, cfg))
    rec01 = np.asarray(scale_depth(recon, cfg))
    n = len(x)
    columns = max(1, min(columns, n))
    rows = math.ceil(n / columns)
    fig = Figure(figsize=(2 * columns * 1.3, rows * 1.45))
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, 2 * columns, squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for i in range(n):
        r, c = divmod(i, columns)
        label = titles[i] if titles is not None else str(i)
        for j, (img, kind) in enumerate(((orig01[i], "orig"), (rec01[i], "recon"))):
            ax = axes[r, 2 * c + j]
            ax.imshow(img, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
            ax.set_title(f"{label} {kind}", fontsize=7)
    fig.suptitle("CAE: original | reconstruction (scaled depth, bright = near)", fontsize=9)
    fig.tight_layout()
    path = os.fspath(path)
    tmp = f"{path}.tmp-{os.getpid()}.png"
    fig.savefig(tmp, dpi=100)
    os.replace(tmp, path)
    return path


# ----------------------------------------------------------------------------------------------
# Checkpoints


def save_cae(path: str, state: TrainState, metadata: dict | None = None,
             overwrite: bool = False) -> str:
    """Save a CAE TrainState (params, batch_stats, opt_state, step) and its config."""
    meta = {"kind": CHECKPOINT_KIND, "format": CHECKPOINT_FORMAT,
            "config": state.cfg.to_dict(), "user": metadata or {}}
    return checkpoint.save(path, state.arrays(), meta, overwrite=overwrite)


def load_cae(path: str) -> tuple[TrainState, dict]:
    """Restore a TrainState saved by `save_cae`: (state, the metadata passed to save_cae)."""
    meta = checkpoint.read_metadata(path)
    if meta.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path} is not a CAE checkpoint (kind {meta.get('kind')!r})")
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: unsupported CAE checkpoint format {meta.get('format')!r}")
    cfg = CAEConfig.from_dict(meta["config"])
    trainer = make_cae_trainer(cfg)
    sample = np.full((1, cfg.image_size, cfg.image_size), cfg.depth_max, np.float32)
    abstract = jax.eval_shape(lambda k: trainer.init(k, sample).arrays(), jax.random.PRNGKey(0))
    arrays, _ = checkpoint.restore(path, abstract)
    return TrainState(cfg=cfg, **arrays), meta.get("user", {})
