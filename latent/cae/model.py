"""The CAE's config, network (encoder, decoder) and input scaling (see `latent.cae`)."""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

DTYPES = ("float32", "bfloat16")  # CAEConfig.dtype's values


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
    dtype: what the wide layers compute in: "float32", or "bfloat16" (mixed precision: the
      convolutions, BatchNorm outputs and activations of every layer but the code layer and the
      output layer in bfloat16; parameters, BatchNorm statistics, the optimiser's state, the
      code and the loss in float32). bfloat16 runs on a GPU's tensor cores whatever the matmul
      precision; "float32" under matmul precision "highest" is full float32.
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
    dtype: str = dataclasses.field(default="float32", metadata={"omit_when_default": True})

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
        if self.dtype not in DTYPES:
            raise ValueError(f"CAEConfig.dtype must be one of {DTYPES}, got {self.dtype!r}")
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
        last = len(cfg.channels) - 1
        for i, c in enumerate(cfg.channels):
            # the code layer computes in float32: the code is the 8D object feature
            dtype = jnp.float32 if conv_code and i == last else cfg.dtype
            x = nn.Conv(c, (cfg.kernel, cfg.kernel), padding="SAME", use_bias=False,
                        dtype=dtype, name=f"conv{i}")(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=momentum,
                             epsilon=cfg.bn_epsilon, dtype=dtype, name=f"bn{i}")(x)
            if not (conv_code and i == last):
                x = nn.relu(x)
            x = nn.max_pool(x, (2, 2), strides=(2, 2))
        x = x.reshape(x.shape[0], -1)
        if not conv_code:
            x = nn.Dense(cfg.code_dim, dtype=jnp.float32, name="code")(x)
        return x.astype(jnp.float32)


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
            x = nn.relu(nn.Dense(s * s * cfg.channels[-1], dtype=cfg.dtype, name="uncode")(z))
            x = x.reshape(n, s, s, cfg.channels[-1])
        last = len(cfg.channels) - 1
        for j, c in enumerate(reversed(cfg.channels)):
            x = nn.Conv(c, (cfg.kernel, cfg.kernel), padding="SAME", use_bias=False,
                        dtype=cfg.dtype, name=f"conv{last - j}")(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=momentum,
                             epsilon=cfg.bn_epsilon, dtype=cfg.dtype, name=f"bn{last - j}")(x)
            x = _upsample(nn.relu(x))
        # the logits in float32: the loss and the reconstructions are read from them
        x = nn.Conv(1, (cfg.kernel, cfg.kernel), padding="SAME", dtype=jnp.float32,
                    name="out")(x)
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


def downsample(images, size: int | None) -> np.ndarray:
    """Block-average square images [N, S, S] to [N, size, size] (S divisible by size; None or
    S: unchanged), as the CAE's inputs are made smaller than the camera's."""
    images = np.asarray(images, np.float32)
    if size is None or images.shape[1] == size:
        return images
    s = images.shape[1]
    if s % size:
        raise ValueError(f"cae_image_size {size} does not divide the images' side {s}")
    f = s // size
    return images.reshape(len(images), size, f, size, f).mean(axis=(2, 4))
