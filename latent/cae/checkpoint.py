"""A trained CAE on disk: its TrainState and config through `latent.checkpoint` (orbax).

A checkpoint saved without the optimiser (`optimizer=False`, a third of the size: Adadelta keeps
two accumulators per parameter) encodes and reconstructs exactly as the trained state; loaded,
its optimiser state is Adadelta's fresh one, so training on from it is not the uninterrupted
run's."""

from __future__ import annotations

import jax
import numpy as np

from latent import checkpoint
from latent.cae.model import CAEConfig
from latent.cae.train import TrainState, make_cae_trainer, optimizer

CHECKPOINT_KIND = "latent.cae"
CHECKPOINT_FORMAT = 2  # 2: "optimizer" says whether opt_state is stored (format 1: always)
READABLE_FORMATS = (1, 2)


def save_cae(path: str, state: TrainState, metadata: dict | None = None,
             overwrite: bool = False, optimizer: bool = True) -> str:
    """Save a CAE TrainState (params, batch_stats, step, and opt_state unless optimizer=False)
    and its config."""
    meta = {"kind": CHECKPOINT_KIND, "format": CHECKPOINT_FORMAT, "optimizer": bool(optimizer),
            "config": state.cfg.to_dict(), "user": metadata or {}}
    arrays = state.arrays()
    if not optimizer:
        del arrays["opt_state"]
    return checkpoint.save(path, arrays, meta, overwrite=overwrite)


def load_cae(path: str) -> tuple[TrainState, dict]:
    """Restore a TrainState saved by `save_cae`: (state, the metadata passed to save_cae)."""
    meta = checkpoint.read_metadata(path)
    if meta.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path} is not a CAE checkpoint (kind {meta.get('kind')!r})")
    if meta.get("format") not in READABLE_FORMATS:
        raise ValueError(f"{path}: unsupported CAE checkpoint format {meta.get('format')!r}")
    cfg = CAEConfig.from_dict(meta["config"])
    trainer = make_cae_trainer(cfg)
    sample = np.full((1, cfg.image_size, cfg.image_size), cfg.depth_max, np.float32)
    abstract = jax.eval_shape(lambda k: trainer.init(k, sample).arrays(), jax.random.PRNGKey(0))
    if not meta.get("optimizer", True):
        del abstract["opt_state"]
    arrays, _ = checkpoint.restore(path, abstract)
    # uncommitted, as a trained state's arrays are: orbax commits them to a device, and jit
    # compiles its programs again for committed arguments (the CAE's forward and encoder)
    arrays = jax.device_put(jax.tree.map(np.asarray, arrays))
    if "opt_state" not in arrays:
        arrays["opt_state"] = jax.jit(optimizer(cfg).init)(arrays["params"])
    return TrainState(cfg=cfg, **arrays), meta.get("user", {})
