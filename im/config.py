"""Every hyper-parameter of the intrinsic-motivation stage, with the paper's defaults."""

from __future__ import annotations

import dataclasses

ACTIVATIONS = ("relu", "linear")
MODEL_KINDS = ("forward", "inverse")
OPTIMIZERS = ("adam", "sgd", "rmsprop")
TRAIN_KERNELS = ("xla", "fused")
THETA_MODES = ("fixed", "adaptive")
REGION_MODES = ("frozen", "adaptive")


@dataclasses.dataclass(frozen=True)
class ExplorationConfig:
    """Local models, learning progress and the exploration loop (paper Sections III-D and IV).

    epsilon: probability of picking a uniformly random region instead of the highest-LP one.
    theta: LP window; gamma_n is the mean error over theta + 1 update cycles.
    theta_mode: "fixed" (the paper: theta throughout) or "adaptive": one window for all
      regions that starts at theta and moves by one cycle per step within [theta_min,
      theta_max], after the dynamic prediction-error buffer of Schillaci, Ciria and Lara
      (2020): it grows while the learner's overall error rises (a longer window steadies LP
      when errors are noisy or worsening) and shrinks while it falls (a shorter one follows
      progress sooner). The overall error is the mean of every trained region's latest e_n;
      its trend is the least-squares slope over the last `theta_trend` steps (no change with
      fewer than 2 steps or a zero slope). Every region's LP is recomputed with the new window.
    regions_mode: "frozen" (the paper: the bootstrap's regions throughout) or "adaptive":
      every `refit_period` steps the run's mixture is refitted on every interaction seen so
      far and a region may split (`im.region_adaptation`: `refit_iterations` warm-started EM
      iterations; a split when a region's LP <= split_lp, it holds >= split_min_points seen
      interactions and two Gaussians beat one by a BIC gain > split_bic; at most max_splits
      per run, each in a region slot of its own). refit_reg_covar is added to the refitted
      covariances' diagonals (scikit-learn's default). Needs full-covariance GMM regions.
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
    eval_block: a step's test rows of the updated region (`RegionTestRows`) are evaluated in
      blocks of this many, only as many blocks as the region has rows, so that a width padded
      far past them (the sweep's: a run's test count) costs no work past them (None: the whole
      padded width in one pass). Sums in another order: equal to rounding.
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
    theta_mode: str = dataclasses.field(default="fixed", metadata={"omit_when_default": True})
    theta_min: int = dataclasses.field(default=4, metadata={"omit_when_default": True})
    theta_max: int = dataclasses.field(default=64, metadata={"omit_when_default": True})
    theta_trend: int = dataclasses.field(default=16, metadata={"omit_when_default": True})
    regions_mode: str = dataclasses.field(default="frozen", metadata={"omit_when_default": True})
    refit_period: int = dataclasses.field(default=50, metadata={"omit_when_default": True})
    refit_iterations: int = dataclasses.field(default=10, metadata={"omit_when_default": True})
    max_splits: int = dataclasses.field(default=2, metadata={"omit_when_default": True})
    split_min_points: int = dataclasses.field(default=64, metadata={"omit_when_default": True})
    split_bic: float = dataclasses.field(default=10.0, metadata={"omit_when_default": True})
    split_lp: float = dataclasses.field(default=0.0, metadata={"omit_when_default": True})
    refit_reg_covar: float = dataclasses.field(default=1e-6,
                                               metadata={"omit_when_default": True})
    eval_block: int | None = dataclasses.field(default=512, metadata={"omit_when_default": True})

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
        if self.eval_block is not None and self.eval_block < 1:
            raise ValueError(f"eval_block must be None or >= 1, got {self.eval_block}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.theta_mode not in THETA_MODES:
            raise ValueError(f"theta_mode must be one of {THETA_MODES}, got {self.theta_mode!r}")
        if self.theta_mode == "adaptive" and not (
                1 <= self.theta_min <= self.theta <= self.theta_max):
            raise ValueError(f"adaptive theta needs 1 <= theta_min <= theta <= theta_max, got "
                             f"{self.theta_min}, {self.theta}, {self.theta_max}")
        if self.theta_trend < 2:
            raise ValueError(f"theta_trend must be >= 2 steps, got {self.theta_trend}")
        if self.regions_mode not in REGION_MODES:
            raise ValueError(f"regions_mode must be one of {REGION_MODES}, got "
                             f"{self.regions_mode!r}")
        if self.regions_mode == "adaptive" and not 1 <= self.refit_period < self.steps:
            raise ValueError(f"refit_period must be in [1, steps - 1] = [1, {self.steps - 1}] "
                             f"(a refit between steps), got {self.refit_period}")
        for name in ("refit_iterations", "split_min_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_splits < 0:
            raise ValueError(f"max_splits must be >= 0, got {self.max_splits}")
        if self.split_bic != self.split_bic:  # nan
            raise ValueError("split_bic must be a number (inf: never split), got nan")
        if self.split_lp != self.split_lp:
            raise ValueError("split_lp must be a number (inf: any LP), got nan")
        if not self.refit_reg_covar > 0:
            raise ValueError(f"refit_reg_covar must be > 0, got {self.refit_reg_covar}")

    @property
    def adaptive_regions(self) -> bool:
        return self.regions_mode == "adaptive"

    @property
    def region_slots(self) -> int:
        """Local models and region buffers a run holds: its regions, plus room for splits."""
        return self.n_regions + (self.max_splits if self.adaptive_regions else 0)

    @property
    def log_size(self) -> int:
        """Most interactions a run sees: every region's initial set and every step's sample."""
        return self.n_regions * self.initial_samples + self.steps * self.k

    @property
    def buffer_size(self) -> int:
        """Most interactions one region can hold: its initial set plus every step's sample;
        with adaptive regions, every interaction the run sees (a refit may gather them all)."""
        if self.adaptive_regions:
            return self.log_size
        return self.initial_samples + self.steps * self.k
