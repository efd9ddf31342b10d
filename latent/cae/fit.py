"""The CAE's whole training, `fit_cae`: epochs of the jitted trainer (`latent.cae.train`),
saved now and then with `latent.cae.checkpoint` so that an interrupted training resumes."""

from __future__ import annotations

import collections
import hashlib
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from latent.cae.checkpoint import load_cae, save_cae
from latent.cae.model import CAEConfig, check_images
from latent.cae.train import TrainState, make_cae_trainer, reconstruction_error

EPOCHS_IN_FLIGHT = 4


def fit_cae(images, cfg: CAEConfig | None = None, progress: bool = True,
            key: jax.Array | None = None, checkpoint: str | None = None,
            checkpoint_s: float = 300.0, tag: str = "", log=None) -> tuple[TrainState, dict]:
    """Train a CAE on depth images (m) [N, S, S] for cfg.epochs epochs.

    Args:
      cfg: the CAE's config (default: CAEConfig(), the paper's).
      key: PRNG key for initialisation and shuffling (default: PRNGKey(cfg.seed)).
      checkpoint: a folder where the training state (optimiser included) is saved after an epoch
        whenever `checkpoint_s` seconds have passed since the last save, and from which a later
        call resumes: the result is then bit-identical to an uninterrupted run's, since epoch e
        shuffles with fold_in(key, e) whatever came before. Only a checkpoint of the same
        images, key, `tag` and config but for `epochs` (no more epochs than asked for) is
        resumed; any other is replaced. The caller deletes the folder when it is done with it.
      tag: what else the training depends on that the config does not say (e.g. the matmul
        precision), stored and compared as a string.
      log: where the resume is reported (print-like; default: nowhere).
    Returns (state, history) with history["loss"]: mean training-mode BCE per epoch,
    history["epoch_s"]: seconds from one epoch's end to the next's as the host sees them (the
    first from the start, its compile included), history["final"]: `reconstruction_error` at
    the end (eval mode, after BatchNorm recalibration if cfg.recalibrate_bn),
    history["resumed_at"]: the epoch training resumed from (0: from the start).
    """
    cfg = CAEConfig() if cfg is None else cfg
    x = check_images(images, cfg)
    trainer = make_cae_trainer(cfg)
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    init_key, train_key = jax.random.split(key)
    identity = _training_identity(cfg, key, x, tag)
    resumed = _resume(checkpoint, identity, cfg, log) if checkpoint else None
    if resumed is None:
        state, losses, times = trainer.init(init_key, x[:1]), [], []
    else:
        state, losses, times = resumed
    first = len(losses)
    xd = jnp.asarray(x)
    epochs = range(first, cfg.epochs)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        epochs = bar = tqdm(epochs, desc="CAE", unit="epoch", initial=first, total=cfg.epochs)
    # Epochs run ahead of the host by up to EPOCHS_IN_FLIGHT: an epoch's loss is read (which
    # waits for it) only when that many later ones are queued, so the device never waits for
    # Python between epochs (which other threads of a sweep may hold up); memory: that many
    # training states at once
    pending = collections.deque()
    ended = saved_at = time.perf_counter()

    def read(count):
        nonlocal ended
        for _ in range(count):
            losses.append(float(pending.popleft()))
            now = time.perf_counter()
            times.append(now - ended)
            ended = now

    # every epoch's shuffling key at once (the same keys: fold_in is exact integer arithmetic)
    epoch_keys = np.asarray(jax.vmap(jax.random.fold_in, (None, 0))(
        train_key, jnp.arange(first, cfg.epochs))) if cfg.epochs > first else None
    for epoch in epochs:
        state, loss = trainer.train_epoch(state, epoch_keys[epoch - first], xd, validate=False)
        pending.append(loss)
        read(max(0, len(pending) - EPOCHS_IN_FLIGHT))
        if bar is not None and losses:
            bar.set_postfix(bce=f"{losses[-1]:.5f}")
        if checkpoint and time.perf_counter() - saved_at >= checkpoint_s:
            read(len(pending))
            _save_training(checkpoint, state, identity, losses, times)
            saved_at = time.perf_counter()
    read(len(pending))
    if bar is not None:
        bar.close()
    if cfg.recalibrate_bn and cfg.epochs > 0:
        state = trainer.recalibrate(state, x)
    history = {"loss": np.asarray(losses, np.float64), "epoch_s": np.asarray(times),
               "final": reconstruction_error(state, x), "resumed_at": first}
    return state, history


def _training_identity(cfg: CAEConfig, key, images: np.ndarray, tag: str) -> dict:
    """What a training checkpoint must match to be resumed (the config but for epochs)."""
    config = cfg.to_dict()
    del config["epochs"]
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    identity = {"config": config, "key": np.asarray(key).tolist(),
                "images": hashlib.sha256(np.ascontiguousarray(images, np.float32)).hexdigest(),
                "tag": str(tag)}
    return json.loads(json.dumps(identity))  # as the checkpoint's JSON metadata gives it back


def _save_training(path: str, state: TrainState, identity: dict, losses: list,
                   times: list) -> None:
    save_cae(path, state, {"training": identity, "loss": losses, "epoch_s": times},
             overwrite=True, optimizer=True)


def _resume(path: str, identity: dict, cfg: CAEConfig, log):
    """(state, losses, epoch seconds) of the training checkpoint at `path` if it belongs to this
    training (`_training_identity`) and has at most cfg.epochs epochs; else None."""
    if not os.path.isdir(path):
        return None
    say = log or (lambda _msg: None)
    try:
        state, user = load_cae(path)
    except Exception as e:  # noqa: BLE001  (orbax and tensorstore raise many types)
        say(f"CAE: the training checkpoint {path} is unreadable ({type(e).__name__}: {e}); "
            "training from the start")
        return None
    losses = list(user.get("loss", []))
    if user.get("training") != identity or not losses or len(losses) > cfg.epochs:
        say(f"CAE: the training checkpoint {path} is of another training; training from the "
            "start")
        return None
    say(f"CAE: resuming from the training checkpoint at epoch {len(losses)} of {cfg.epochs}")
    return state.replace(cfg=cfg), losses, list(user.get("epoch_s", [0.0] * len(losses)))
