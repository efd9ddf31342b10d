"""The paper's main comparison, end to end: dataset -> object codes -> regions -> exploration.

A first slice of the sweep (issue 5): every method's runs share the pool; run r draws its own
bootstrap (inside the region stage) and its own test split, the same for every method, while the
exploration's random draws are independent per method and run (the statistics assume
independent samples). Model inputs and targets are min-max scaled over the pool (the paper does
not say how it scaled them; scaling makes the MSE comparable across outcome components).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from im.config import ExplorationConfig
from im.exploration import make_explorer, model_io, run_many
from latent import regions as region_mod
from latent.triplet import apply_scaler, fit_scaler

METHOD_ORDER = ("latent", "object", "action", "outcome", "random")
PAPER_NAMES = {"latent": "LatentIM", "object": "ObjectIM", "action": "ActionIM",
               "outcome": "OutcomeIM", "random": "RandomIM"}


@dataclasses.dataclass(frozen=True)
class ComparisonConfig:
    """n_runs: independent runs per method; test_fraction: share of the pool held out for the
    weighted MSE (never sampled); chunk: runs per device call (None: all at once)."""

    n_runs: int = 40
    test_fraction: float = 0.2
    methods: tuple[str, ...] = METHOD_ORDER
    seed: int = 0
    chunk: int | None = None

    def __post_init__(self):
        if self.n_runs < 1:
            raise ValueError(f"n_runs must be >= 1, got {self.n_runs}")
        if not 0.0 < self.test_fraction < 1.0:
            raise ValueError(f"test_fraction must be in (0, 1), got {self.test_fraction}")
        for m in self.methods:
            region_mod.method_key(m)  # raises on an unknown method


def main_comparison(data, image_codes, cfg: ComparisonConfig | None = None,
                    explore: ExplorationConfig | None = None,
                    region_cfgs: region_mod.RegionConfigs | None = None, log=print):
    """Returns {method: {"mse": [R, steps], "initial_mse": [R], "region": [R, steps],
    "lp": [R, steps, n_regions], "labels": [R, N]}} (numpy)."""
    cfg = cfg or ComparisonConfig()
    explore = explore or ExplorationConfig()
    region_cfgs = region_cfgs or region_mod.RegionConfigs()
    if region_cfgs.n_regions != explore.n_regions:
        raise ValueError(f"region stage makes {region_cfgs.n_regions} regions, the exploration "
                         f"expects {explore.n_regions}")
    _, codes, actions, outcomes = region_mod.dataset_inputs(data, image_codes)
    scaled = [apply_scaler(fit_scaler(x), x) for x in (codes, actions, outcomes)]
    inputs, targets = model_io(explore, *scaled)
    n = inputs.shape[0]
    key = jax.random.key(cfg.seed)
    k_regions, k_split, k_explore = jax.random.split(key, 3)
    tests = jax.vmap(lambda k: jax.random.uniform(k, (n,)) < cfg.test_fraction)(
        jax.random.split(k_split, cfg.n_runs))
    explorer = make_explorer(explore, inputs.shape[1], targets.shape[1])
    out = {}
    for index, method in enumerate(cfg.methods):
        run_keys = jax.random.split(jax.random.fold_in(k_explore, index), cfg.n_runs)
        labels, _ = region_mod.form_regions_batch(jax.random.split(k_regions, cfg.n_runs),
                                                  method, codes, actions, outcomes, region_cfgs)
        _, rec, initial = run_many(explorer, run_keys, jnp.asarray(inputs),
                                   jnp.asarray(targets), jnp.asarray(labels), tests, cfg.chunk)
        out[method] = {"mse": np.asarray(rec.mse), "initial_mse": np.asarray(initial),
                       "region": np.asarray(rec.region), "lp": np.asarray(rec.lp),
                       "labels": np.asarray(labels)}
        if log:
            final = out[method]["mse"][:, -1]
            log(f"{PAPER_NAMES[region_mod.method_key(method)]:>9}: final weighted MSE "
                f"{final.mean():.5f} +- {final.std():.5f} (n={cfg.n_runs})")
    return out


def plot_mse(results, path, title="Weighted MSE during exploration"):
    """Mean +- std of the weighted MSE over runs, one line per method (the paper's Fig. 4a)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for method, res in results.items():
        mse = res["mse"]
        t = np.arange(1, mse.shape[1] + 1)
        mean, std = mse.mean(0), mse.std(0)
        ax.plot(t, mean, label=PAPER_NAMES[region_mod.method_key(method)])
        ax.fill_between(t, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("exploration step")
    ax.set_ylabel("weighted MSE (test split)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
