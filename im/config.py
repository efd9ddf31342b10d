"""Every hyper-parameter of the intrinsic-motivation stage, with the paper's defaults."""

from __future__ import annotations

import dataclasses

ACTIVATIONS = ("relu", "linear")
MODEL_KINDS = ("forward", "inverse")
OPTIMIZERS = ("adam", "sgd", "rmsprop")
TRAIN_KERNELS = ("xla", "fused")


@dataclasses.dataclass(frozen=True)
class ExplorationConfig:
    """Local models, learning progress and the exploration loop (paper Sections III-D and IV).

    epsilon: probability of picking a uniformly random region instead of the highest-LP one.
    theta: LP window; gamma_n is the mean error over theta + 1 update cycles.
    k: interactions sampled from the selected region per step (the paper's kappa).
    steps: exploration steps.
    epochs: training epochs over all the data the selected region has seen, per step.
    batch_size: minibatch size within an epoch (Keras' default, which the paper used).
    max_batches_per_epoch: cap on minibatches per epoch (None: a full pass, as in the paper);
      a cap trades faithfulness for speed on large regions.
    hidden: hidden units of the one-hidden-layer model.
    activation: "relu" (paper) or "linear" (the Appendix's ablation).
    model: "forward" ([I_enc, A] -> O) or "inverse" ([I_enc, O] -> A, the Appendix).
    n_regions: number of regions (and local models).
    initial_samples: interactions each model is first trained on, from its own region.
    initial_epochs: epochs of that first training.
    optimizer, learning_rate: optax optimiser per local model. Adam at 1e-3 is Keras' default
      optimiser setting and what an MLP regressor of this size trains well with.
    minibatches_per_iteration: minibatch updates per iteration of the training loop (the loop
      runs ceil(batches / this) times; updates past a pass's end are masked out). The same
      training for any value, bit for bit; larger values trade a few wasted updates for fewer
      loop iterations, whose fixed cost bounds the scan on a GPU (benchmarks/exploration_scan).
    train_kernel: how a region's model is trained at each step. "xla": `local_models.train`'s
      minibatch loop, XLA loops. "fused": `fused_training`, the whole call (every epoch and
      minibatch) as one Pallas kernel per run on a GPU, in Pallas' interpreter elsewhere; the
      same algorithm, not bit-identical (matmul summation order; adam or sgd; batch_size a power
      of two >= 16).
    fused_num_warps: GPU warps per run's program of the fused kernel (Triton's num_warps).
    fused_moments_in_memory: the fused kernel keeps Adam's moments in GPU memory, read and
      written at every update, instead of on chip beside the parameters (the same values).
    fused_hidden_chunk: the fused kernel works through the hidden layer in chunks of this many
      units (a power of two >= 16; None: all at once), so that its temporaries need fewer
      registers; the first layer is recomputed in the backward pass.
    """

    epsilon: float = 0.3
    theta: int = 16
    k: int = 16
    steps: int = 400
    epochs: int = 5
    batch_size: int = 32
    max_batches_per_epoch: int | None = None
    hidden: int = 512
    activation: str = "relu"
    model: str = "forward"
    n_regions: int = 5
    initial_samples: int = 128
    initial_epochs: int = 5
    optimizer: str = "adam"
    learning_rate: float = 1e-3
    # result-neutral: the same training bit for bit, so left out of the sweep's config hashes
    minibatches_per_iteration: int = dataclasses.field(default=1,
                                                       metadata={"result_neutral": True})
    # added later: left out of the sweep's config hashes while at their defaults
    train_kernel: str = dataclasses.field(default="xla", metadata={"omit_when_default": True})
    fused_num_warps: int = dataclasses.field(default=8, metadata={"omit_when_default": True})
    fused_moments_in_memory: bool = dataclasses.field(default=False,
                                                      metadata={"omit_when_default": True})
    fused_hidden_chunk: int | None = dataclasses.field(default=None,
                                                       metadata={"omit_when_default": True})

    def __post_init__(self):
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")
        for name in ("theta", "k", "steps", "epochs", "batch_size", "hidden", "n_regions",
                     "initial_samples", "minibatches_per_iteration"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.initial_epochs < 0:
            raise ValueError(f"initial_epochs must be >= 0, got {self.initial_epochs}")
        if self.max_batches_per_epoch is not None and self.max_batches_per_epoch < 1:
            raise ValueError("max_batches_per_epoch must be None or >= 1")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        if self.model not in MODEL_KINDS:
            raise ValueError(f"model must be one of {MODEL_KINDS}, got {self.model!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.train_kernel not in TRAIN_KERNELS:
            raise ValueError(f"train_kernel must be one of {TRAIN_KERNELS}, got "
                             f"{self.train_kernel!r}")
        if self.fused_num_warps < 1 or self.fused_num_warps & (self.fused_num_warps - 1):
            raise ValueError(f"fused_num_warps must be a power of two, got "
                             f"{self.fused_num_warps}")
        chunk = self.fused_hidden_chunk
        if chunk is not None and (chunk < 16 or chunk & (chunk - 1)):
            raise ValueError(f"fused_hidden_chunk must be None or a power of two >= 16, got "
                             f"{chunk}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")

    @property
    def buffer_size(self) -> int:
        """Most interactions one region can hold: its initial set plus every step's sample."""
        return self.initial_samples + self.steps * self.k
