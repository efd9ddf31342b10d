"""Saving and restoring pytrees of arrays with orbax-checkpoint, plus a JSON metadata dict.

A checkpoint is one directory written by orbax (``orbax.checkpoint.Checkpointer`` over a
``CompositeCheckpointHandler``) with two items:

* ``state``: the pytree, through ``StandardSave``/``StandardRestore`` (tensorstore/OCDBT);
* ``metadata``: a JSON-serialisable dict, through ``JsonSave``/``JsonRestore``.

Both items are committed together: orbax writes into ``<path>.orbax-checkpoint-tmp`` and renames
it to ``<path>`` when everything is on disk, so a reader sees the whole checkpoint or none of it.
Overwriting (``overwrite=True``) writes the new checkpoint beside the old one first and then swaps
them by renames, so a complete checkpoint exists at every moment except between two renames.

Leaves may be ``jax.Array`` or ``numpy.ndarray`` (numpy and Python scalars are stored as 0-d
arrays). Restored leaves have the same dtypes, shapes and values (bit for bit) and come back as
``jax.Array`` where a ``jax.Array`` was saved and ``numpy.ndarray`` where numpy was.

Without ``target``, the tree comes back as orbax rebuilds it: nested dicts and lists, with
NamedTuples (e.g. optax states) as lists and empty nodes as ``None``. Pass ``target`` (a pytree
of the same structure whose leaves are arrays or ``jax.ShapeDtypeStruct``) to get the exact
structure back, e.g. ``jax.eval_shape(init_fn, ...)`` of the state that was saved.

The module knows nothing about any model, so the CAE (``latent.cae``) and the VAE can share it.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import threading
import uuid
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

_STATE = "state"
_METADATA = "metadata"


def _leaf_to_array(x):
    """numpy/Python scalars -> 0-d numpy arrays (orbax's StandardSave rejects numpy scalars)."""
    if isinstance(x, jax.Array | np.ndarray):
        return x
    if isinstance(x, np.generic | int | float | bool | complex):
        return np.asarray(x)
    raise TypeError(f"checkpoint leaves must be arrays or scalars, got {type(x).__name__}")


def _abstract(x):
    if isinstance(x, jax.ShapeDtypeStruct):
        return x
    x = _leaf_to_array(x)
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype)


def _check_metadata(metadata) -> dict:
    if metadata is None:
        return {}
    if not isinstance(metadata, dict):
        raise TypeError(f"metadata must be a dict, got {type(metadata).__name__}")
    try:
        # Round trip now, so a non-serialisable value fails before anything is written, and the
        # restored dict equals what JSON gives back (tuples become lists).
        return json.loads(json.dumps(metadata))
    except (TypeError, ValueError) as e:
        raise TypeError(f"metadata must be JSON-serialisable: {e}") from e


# orbax's checkpointers are not safe to run from two threads at once (seen with two saves to
# different paths: one's temporary directory was removed under the other), so a process's
# saves and reads take turns
_ORBAX = threading.RLock()


def _one_at_a_time(fn):
    @functools.wraps(fn)
    def locked(*args, **kwargs):
        with _ORBAX:
            return fn(*args, **kwargs)

    return locked


@_one_at_a_time
def save(path: str | os.PathLike, pytree: Any, metadata: dict | None = None,
         overwrite: bool = False) -> str:
    """Write `pytree` and the JSON-serialisable `metadata` as one orbax checkpoint directory.

    Returns the absolute path. Raises FileExistsError if `path` exists and not `overwrite`.
    """
    path = os.path.abspath(os.fspath(path))
    meta = _check_metadata(metadata)
    tree = jax.tree.map(_leaf_to_array, pytree)
    several = jax.process_count() > 1
    if several:
        # multi-host: every process holds the same (replicated, host-local) values, which orbax
        # refuses to write as jax.Arrays; as numpy they are written once, by the primary host.
        # All processes still call save (orbax synchronises them), on a shared file system.
        tree = jax.tree.map(np.asarray, tree)
    exists = os.path.exists(path)
    if exists and not overwrite:
        raise FileExistsError(f"checkpoint {path} exists; pass overwrite=True to replace it")
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    target = path
    if exists:
        # Write beside the old one, then swap, so there is always a complete checkpoint.
        # (one name for all processes of a multi-host run, which must write the same place)
        suffix = "multihost" if several else uuid.uuid4().hex[:8]
        target = os.path.join(parent, f".{os.path.basename(path)}.new-{suffix}")
    args = ocp.args.Composite(**{_STATE: ocp.args.StandardSave(tree),
                                 _METADATA: ocp.args.JsonSave(meta)})
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        ckptr.save(target, args)
    if exists and jax.process_index() == 0:  # the swap happens once, on the primary host
        old = os.path.join(parent, f".{os.path.basename(path)}.old-{uuid.uuid4().hex[:8]}")
        os.rename(path, old)
        os.rename(target, path)
        shutil.rmtree(old, ignore_errors=True)
    if several:  # no process reads the checkpoint before it is in place
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"checkpoint saved: {path}")
    return path


def _check_exists(path: str) -> None:
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no checkpoint at {path}")


@_one_at_a_time
def read_metadata(path: str | os.PathLike) -> dict:
    """The metadata dict of the checkpoint at `path`, without reading its arrays."""
    path = os.path.abspath(os.fspath(path))
    _check_exists(path)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        restored = ckptr.restore(path, ocp.args.Composite(**{_METADATA: ocp.args.JsonRestore()}))
    return dict(restored[_METADATA] or {})


@_one_at_a_time
def restore(path: str | os.PathLike, target: Any = None) -> tuple[Any, dict]:
    """Read the checkpoint at `path`: ``(pytree, metadata)``.

    target: optional pytree with the saved structure (leaves: arrays or ShapeDtypeStruct) to
      restore into. Its leaves must match the stored ones in name, shape and dtype
      (ValueError otherwise); the result then has exactly the target's structure.
    """
    path = os.path.abspath(os.fspath(path))
    _check_exists(path)
    if target is None:
        abstract = _stored_abstract(path)
    else:
        abstract = jax.tree.map(_on_this_host, jax.tree.map(_abstract, target))
        _check_target(path, abstract)
    state_args = ocp.args.StandardRestore(abstract)
    args = ocp.args.Composite(**{_STATE: state_args, _METADATA: ocp.args.JsonRestore()})
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        restored = ckptr.restore(path, args)
    return restored[_STATE], dict(restored[_METADATA] or {})


def _stored_tree(path: str):
    """The stored state's tree of orbax array metadata (shape, dtype, sharding), arrays unread."""
    return ocp.StandardCheckpointHandler().metadata(epath.Path(path) / _STATE).tree


def _on_this_host(leaf):
    """A ShapeDtypeStruct without sharding gets this process's first device.

    Without it orbax falls back to the sharding recorded at save time and refuses a checkpoint
    written on other devices (a GPU sweep restored on a CPU: "Topology mismatch")."""
    if isinstance(leaf, jax.ShapeDtypeStruct) and leaf.sharding is None:
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype,
                                    sharding=jax.sharding.SingleDeviceSharding(jax.local_devices()[0]))
    return leaf


def _stored_abstract(path: str):
    """The stored tree as restore targets: jax.Array leaves onto this host's first device,
    numpy leaves (saved without sharding) as numpy."""
    stored = _stored_tree(path)

    def leaf(m):
        if getattr(m, "sharding", None) is None:
            return np.empty(m.shape, m.dtype)
        return _on_this_host(jax.ShapeDtypeStruct(m.shape, m.dtype))

    return jax.tree.map(leaf, stored, is_leaf=lambda x: hasattr(x, "shape") and hasattr(x, "dtype"))


def _check_target(path: str, abstract) -> None:
    """Refuse a target whose leaves differ from the stored ones in name, shape or dtype.

    (Orbax would cast a stored array to a target's different dtype without a word.)
    """
    stored = ocp.tree.to_flat_dict(_stored_tree(path))
    wanted = ocp.tree.to_flat_dict(abstract)
    if set(stored) != set(wanted):
        missing = sorted("/".join(k) for k in set(wanted) - set(stored))
        extra = sorted("/".join(k) for k in set(stored) - set(wanted))
        raise ValueError(f"checkpoint {path} does not match the target structure: target leaves "
                         f"not stored: {missing[:5]}; stored leaves not in target: {extra[:5]}")
    for key, want in wanted.items():
        got = stored[key]
        if tuple(got.shape) != tuple(want.shape) or np.dtype(got.dtype) != np.dtype(want.dtype):
            raise ValueError(f"checkpoint leaf {'/'.join(key)} is {tuple(got.shape)} {got.dtype}, "
                             f"target wants {tuple(want.shape)} {want.dtype}")
