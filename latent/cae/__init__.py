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
* Resume: with `checkpoint=DIR`, `fit_cae` saves the whole training state every few minutes and
  a later call of the same training resumes from it, bit for bit as if uninterrupted (epoch e
  shuffles with fold_in(key, e)).

The training images are the *distinct* objects' depth images (the dataset stores each once);
every interaction gets its object's code through `interaction_codes` (images[image_index]).
"""

from latent.cae.checkpoint import load_cae, save_cae
from latent.cae.fit import fit_cae
from latent.cae.model import (
    CAE,
    DTYPES,
    CAEConfig,
    Decoder,
    Encoder,
    check_images,
    downsample,
    scale_depth,
    unscale_depth,
)
from latent.cae.train import (
    CAETrainer,
    TrainState,
    encode,
    interaction_codes,
    make_cae_trainer,
    recalibrate_batch_stats,
    reconstruct,
    reconstruction_error,
)

__all__ = ["CAE", "DTYPES", "CAEConfig", "CAETrainer", "Decoder", "Encoder", "TrainState",
           "check_images", "downsample",
           "encode", "fit_cae", "interaction_codes", "load_cae", "make_cae_trainer",
           "recalibrate_batch_stats", "reconstruct", "reconstruction_error", "save_cae",
           "scale_depth", "unscale_depth"]
