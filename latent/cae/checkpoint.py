"""A trained CAE on disk: its TrainState and config through `latent.checkpoint` (orbax)."""

from __future__ import annotations

import jax
import numpy as np

from latent import checkpoint
from latent.cae.model import CAEConfig
from latent.cae.train import TrainState, make_cae_trainer

CHECKPOINT_KIND = "latent.cae"
CHECKPOINT_FORMAT = 1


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
